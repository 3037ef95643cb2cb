"""The health verdict of a run: did the converters stay where a controlled microgrid stays?

Judged from the measurements every converter publishes each period (``Meas``: omega_i, |v_o,i|,
the filtered P_i and Q_i), one at a time, so the launcher can keep up with the traffic and the
in-process reference calls the same code on the same values: both give the same verdict, bit for
bit. The bands are the scenario's [health] section (gridswarm/scenario/health.py):

* a converter is judged while it is in service with its own contactor closed, from the first
  period its voltage |v_o,i| or its voltage set point E*_i in force reaches the operating band's
  lower edge (a black start's dark converters, a leader's ramp from E* = 0 of Section 6.1.1 and
  an unconnected follower's synchronisation are not; a converter that starts below the band is);
* for each of frequency, voltage and |S| = sqrt(P^2 + Q^2), the net time out of a band (time
  outside, less the time back inside since, never below zero) is what counts: a transient of any
  size that comes back is no verdict, a value that stays out or an oscillation that spends more
  time outside than inside is. ``dwell_s`` of it outside the operating band (or above the rating)
  is "degraded", outside the limits (or above s_limit x the rating) "unstable";
* a non-finite measurement (any converter, in service or not) is "unstable";
* refused set points above ``refused_max`` of those due (one per measurement) are "degraded".
"""

from __future__ import annotations

import math

from gridswarm.scenario import HealthSettings, Scenario

VERDICTS = ("ok", "degraded", "unstable")  # in order of gravity
QUANTITIES = {"freq": "frequency", "v": "voltage", "s": "|S|"}


class _Band:
    """The net time a quantity of one converter has spent outside [lo, hi]."""

    __slots__ = ("hi", "lo", "longest", "net", "since", "start", "worst")

    def __init__(self, lo: float, hi: float):
        self.lo, self.hi = lo, hi
        self.net = 0.0  # [s] time outside, less the time back inside since, never below 0
        self.start: float | None = None  # [s] when the excursion under way began
        self.longest = 0.0  # [s] the largest net time of the run
        self.since: float | None = None  # [s] the beginning of that excursion
        self.worst: float | None = None  # the value farthest outside, over the run

    def step(self, x: float, t: float, dt: float) -> None:
        if self.lo <= x <= self.hi:
            if self.net > 0.0:
                self.net = max(0.0, self.net - dt)
                if self.net == 0.0:
                    self.start = None
            return
        if self.start is None:
            self.start = t
        self.net += dt
        if self.net > self.longest:
            self.longest, self.since = self.net, self.start
        if self.worst is None or self.distance(x) > self.distance(self.worst):
            self.worst = x

    def distance(self, x: float) -> float:
        return self.lo - x if x < self.lo else x - self.hi

    def reset(self) -> None:
        self.net, self.start = 0.0, None


class _Converter:
    """What the watch keeps of one converter."""

    __slots__ = (
        "armed",
        "bands",
        "calm",
        "f_max",
        "f_min",
        "inside",
        "nonfinite",
        "p_max",
        "p_min",
        "q_max",
        "q_min",
        "rating",
        "s_max",
        "samples",
        "t_prev",
        "v_max",
        "v_min",
        "watched_s",
    )

    def __init__(self, s: HealthSettings, rating: float):
        self.rating = rating
        self.samples = 0
        self.armed = False
        self.t_prev: float | None = None  # the previous judged measurement's time (None: not judged then)
        self.watched_s = 0.0
        self.nonfinite: float | None = None  # [s] the first non-finite measurement
        self.f_min = self.v_min = self.p_min = self.q_min = math.inf  # extremes while judged [pu]
        self.f_max = self.v_max = self.p_max = self.q_max = self.s_max = -math.inf
        # quantity: (operating band, limits); the limits enclose the band (gridswarm/scenario/health.py)
        self.bands = {
            "freq": (_Band(*s.freq_pu), _Band(*s.freq_limit_pu)),
            "v": (_Band(*s.v_pu), _Band(*s.v_limit_pu)),
            "s": (_Band(0.0, rating), _Band(0.0, s.s_limit * rating)),
        }
        (f_lo, f_hi), (v_lo, v_hi) = s.freq_pu, s.v_pu
        # inside every band: nothing to count (the common case, kept cheap)
        self.inside = lambda f, v, s: f_lo <= f <= f_hi and v_lo <= v <= v_hi and s <= rating
        self.calm = True  # no excursion under way


class HealthWatch:
    """The running judgement of a run's converters ``names`` (case order), fed every measurement
    with ``see``; ``verdict`` at the end. ``f_hz`` is the frequency base (for the reasons' Hz)."""

    def __init__(self, settings: HealthSettings, names: tuple[str, ...], f_hz: float):
        self.settings, self.f_hz = settings, f_hz
        self.dgs = {dg: _Converter(settings, settings.rating(i)) for i, dg in enumerate(names)}

    @classmethod
    def of(cls, sc: Scenario) -> HealthWatch:
        """The watch of a run of ``sc`` (its [health] bands, its converters)."""
        return cls(sc.health, sc.needs_swarm().agents, sc.needs_system().bases.f_hz)

    def see(self, m) -> None:  # noqa: C901
        """One measurement (any object with a ``Meas``'s dg, t, freq, v, p_f, q_f, e_star,
        in_service, pcc_closed) [pu, s]."""
        d = self.dgs.get(m.dg)
        if d is None:
            return
        d.samples += 1
        f, v, p, q = m.freq, m.v, m.p_f, m.q_f
        if not (math.isfinite(f) and math.isfinite(v) and math.isfinite(p) and math.isfinite(q)):
            if d.nonfinite is None:
                d.nonfinite = m.t
            return
        if not (m.in_service and m.pcc_closed) or not (d.armed or self.settings.v_pu[0] <= max(v, m.e_star)):
            if d.t_prev is not None:  # out of service or disconnected: its excursions end here
                d.t_prev, d.calm = None, True
                for pair in d.bands.values():
                    for b in pair:
                        b.reset()
            return
        d.armed = True
        t = m.t
        dt = 0.0 if d.t_prev is None else t - d.t_prev
        d.t_prev = t
        d.watched_s += dt
        s = math.hypot(p, q)
        d.f_min, d.f_max = min(d.f_min, f), max(d.f_max, f)
        d.v_min, d.v_max = min(d.v_min, v), max(d.v_max, v)
        d.p_min, d.p_max = min(d.p_min, p), max(d.p_max, p)
        d.q_min, d.q_max = min(d.q_min, q), max(d.q_max, q)
        d.s_max = max(d.s_max, s)
        if d.calm and d.inside(f, v, s):
            return
        calm = True
        for (band, limit), x in zip(d.bands.values(), (f, v, s)):
            band.step(x, t, dt)
            limit.step(x, t, dt)
            calm = calm and band.start is None
        d.calm = calm

    def verdict(self, refused: int, by_dg: dict[str, int] | None = None) -> dict:
        """``health`` of summary.json: verdict, reasons (text), violations (the same as data),
        the share of set points refused (``refused`` of one per measurement; ``by_dg``: the
        plant's count per converter, for the reason), per converter what was judged (time,
        extremes), and the bands."""
        s = self.settings
        violations = []
        for dg, d in self.dgs.items():
            if d.nonfinite is not None:
                violations.append(dict(dg=dg, quantity="nonfinite", level="unstable", from_s=d.nonfinite))
            for quantity, (band, limit) in d.bands.items():
                for level, b in (("unstable", limit), ("degraded", band)):
                    if b.longest >= s.dwell_s:
                        violations.append(
                            dict(
                                dg=dg,
                                quantity=quantity,
                                level=level,
                                band=[b.lo, b.hi],
                                out_s=b.longest,
                                from_s=b.since,
                                extreme=b.worst,
                            )
                        )
                        break  # the worse level says it all
        samples = sum(d.samples for d in self.dgs.values())
        share = refused / samples if samples else 0.0
        if share > s.refused_max:
            by = {dg: n for dg, n in (by_dg or {}).items() if n}
            violations.append(
                dict(dg=None, quantity="refused", level="degraded", refused=refused, share=share, by_dg=by)
            )
        worst = max((VERDICTS.index(v["level"]) for v in violations), default=0)
        return dict(
            verdict=VERDICTS[worst],
            reasons=[self.reason(v) for v in violations],
            violations=violations,
            refused_share=share,
            converters={dg: self.judged(d) for dg, d in self.dgs.items()},
            bands=dict(
                freq_pu=list(s.freq_pu),
                freq_limit_pu=list(s.freq_limit_pu),
                v_pu=list(s.v_pu),
                v_limit_pu=list(s.v_limit_pu),
                s_limit=s.s_limit,
                dwell_s=s.dwell_s,
                refused_max=s.refused_max,
            ),
        )

    @staticmethod
    def judged(d: _Converter) -> dict:
        seen = d.s_max >= 0  # judged at least once
        return dict(
            judged_s=d.watched_s,
            s_rated_pu=d.rating,
            freq_pu=[d.f_min, d.f_max] if seen else None,
            v_pu=[d.v_min, d.v_max] if seen else None,
            p_pu=[d.p_min, d.p_max] if seen else None,
            q_pu=[d.q_min, d.q_max] if seen else None,
            s_max_pu=d.s_max if seen else None,
        )

    def reason(self, v: dict) -> str:
        if v["quantity"] == "nonfinite":
            return f"{v['dg']}: non-finite measurement at t = {v['from_s']:.3f} s"
        if v["quantity"] == "refused":
            by = "".join(f"; {dg} {n}" for dg, n in v["by_dg"].items())
            return f"{v['refused']} set points refused ({100 * v['share']:.1f} % of those due{by})"
        lo, hi = v["band"]
        where = f"above {hi:.4g} pu" if v["quantity"] == "s" else f"outside {lo:.4g}-{hi:.4g} pu"
        x = v["extreme"]
        hz = f", {x * self.f_hz:.4g} Hz" if v["quantity"] == "freq" else ""
        return (
            f"{v['dg']}: {QUANTITIES[v['quantity']]} {where} for {v['out_s']:.2f} s net from "
            f"t = {v['from_s']:.3f} s (reached {x:.4g} pu{hz})"
        )


def run_status(completed: bool, interrupted: bool, verdict: str) -> str:
    """summary.json ``status``: "interrupted", "error" (the run did not complete), else the health
    verdict ("ok", "degraded", "unstable")."""
    return "interrupted" if interrupted else "error" if not completed else verdict
