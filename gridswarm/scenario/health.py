"""The [health] section: the bands a run's converters are judged against (docs/scenarios.md; the
verdict itself is gridswarm/app/health.py and docs/wire.md).

    [health]
    freq_pu = [0.98, 1.02]       # operating band of each converter's frequency omega_i [pu]
    freq_limit_pu = [0.9, 1.1]   # beyond it the converter is out of control
    v_pu = [0.9, 1.1]            # operating band of its terminal voltage |v_o,i| [pu]
    v_limit_pu = [0.5, 1.5]
    s_rated_pu = 2.0             # its rating |S_i| [pu of S_b]: one for all or one per converter
    s_limit = 3.0                # out of control above s_limit x s_rated_pu
    dwell_s = 1.0                # net time out of a band that counts [s]
    refused_max = 0.01           # the share of set points the plant may refuse

The frequency band is EN 50160's for an island (50 Hz +- 2 %, 49-51 Hz) and the voltage band its
+- 10 %; the limits are far beyond anything a controlled converter does (45-55 Hz). The thesis
gives no converter rating for its simulated cases (Tables 2.5, 3.1, C.1), so the default rating is
twice the case's power base S_b: the bases are chosen near the converters' size (S_b = 10 kVA
for the 15 kVA converters of Chapter 4) and the shipped studies' sustained powers stay below it
(the 69-bus voltage consensus of Fig. 2.20 holds DG7 at 1.42 S_b). Every mistake raises a
ScenarioError naming the file line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from gridswarm.scenario.source import Source, Table

_KEYS = {"freq_pu", "freq_limit_pu", "v_pu", "v_limit_pu", "s_rated_pu", "s_limit", "dwell_s", "refused_max"}


@dataclass(frozen=True)
class HealthSettings:
    """The bands of the health verdict, in pu of the case's bases (module docstring)."""

    freq_pu: tuple[float, float] = (0.98, 1.02)
    freq_limit_pu: tuple[float, float] = (0.9, 1.1)
    v_pu: tuple[float, float] = (0.9, 1.1)
    v_limit_pu: tuple[float, float] = (0.5, 1.5)
    s_rated_pu: float | tuple[float, ...] = 2.0  # one for all, or one per converter in case order
    s_limit: float = 3.0
    dwell_s: float = 1.0
    refused_max: float = 0.01

    def rating(self, i: int) -> float:
        """The rating of the ``i``-th converter [pu of S_b]."""
        return self.s_rated_pu[i] if isinstance(self.s_rated_pu, tuple) else self.s_rated_pu


def _band(sec: Table, key: str, default: tuple[float, float]) -> tuple[float, float]:
    val = sec.raw.get(key, list(default))
    if not (
        isinstance(val, list)
        and len(val) == 2
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in val)
    ):
        raise sec.err(f"key '{key}' must be [lo, hi], two numbers in pu, got {val!r}", key)
    lo, hi = float(val[0]), float(val[1])
    if not 0 <= lo < 1 < hi:
        raise sec.err(f"key '{key}' = {val!r}: must hold 1 pu, with 0 <= lo < 1 < hi", key)
    return lo, hi


def _ratings(sec: Table, agents: tuple[str, ...]) -> float | tuple[float, ...]:
    val = sec.raw.get("s_rated_pu", HealthSettings.s_rated_pu)
    vals = val if isinstance(val, list) else [val]
    if isinstance(val, list) and len(val) != len(agents):
        raise sec.err(
            f"key 's_rated_pu' has {len(val)} entries, expected {len(agents)} (one per converter)", "s_rated_pu"
        )
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0 for v in vals):
        raise sec.err(
            f"key 's_rated_pu' must be a number > 0 [pu of S_b] or one per converter, got {val!r}", "s_rated_pu"
        )
    return tuple(float(v) for v in vals) if isinstance(val, list) else float(val)


def _outside(sec: Table, key: str, band: tuple[float, float], limit: tuple[float, float]) -> None:
    if not (limit[0] <= band[0] and band[1] <= limit[1]):
        raise sec.err(f"key '{key}' = {list(limit)} must enclose the operating band {list(band)}", key)


def parse_health(src: Source, raw: dict, agents: tuple[str, ...]) -> HealthSettings:
    """The [health] section (the defaults without one) of a case whose converters are ``agents``."""
    if "health" in raw and not agents:
        raise src.err("the health verdict judges grid-forming converters ([gfr])", "health")
    sec = Table(src, raw.get("health", {}), "health", _KEYS)
    d = HealthSettings()
    freq, v = _band(sec, "freq_pu", d.freq_pu), _band(sec, "v_pu", d.v_pu)
    freq_limit, v_limit = _band(sec, "freq_limit_pu", d.freq_limit_pu), _band(sec, "v_limit_pu", d.v_limit_pu)
    _outside(sec, "freq_limit_pu", freq, freq_limit)
    _outside(sec, "v_limit_pu", v, v_limit)
    return HealthSettings(
        freq_pu=freq,
        freq_limit_pu=freq_limit,
        v_pu=v,
        v_limit_pu=v_limit,
        s_rated_pu=_ratings(sec, agents),
        s_limit=sec.num("s_limit", d.s_limit, lo=1, lo_open=True),
        dwell_s=sec.num("dwell_s", d.dwell_s, lo=0, lo_open=True),
        refused_max=sec.num("refused_max", d.refused_max, lo=0, hi=1),
    )
