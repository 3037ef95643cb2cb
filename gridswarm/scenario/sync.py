"""The [sync] section: re-synchronisation with the main grid (thesis Chapter 4; docs/resync.md).

    [sync]
    leader = "DG1"          # the agent that sees the PCC (default: the first converter)
    t_start = 5.0           # [s] sync controller on ("synchro"); omit: on an operator "sync" command
    k_ps = 0.0155           # sync PI (4.10), Table 4.3, theta_diff in angle_unit -> rad/s
    k_is = 0.0062
    angle_unit = "deg"      # "deg" (Table 4.3) or "rad"
    clip_pu = 0.003         # optional clip (4.28) of Delta omega*_1 [pu]
    phase_tol_deg = 2.0     # closing conditions (our defaults) ...
    freq_tol_hz = 0.02
    volt_tol_pu = 0.05      # false: not checked
    hold_s = 1.0            # ... held this long before the close request
    pcc_delay_s = 0.0       # delay of the PCC measurement link to the leader [s]
    k_pp_per_mp = 0.1       # power PI (4.12) as K_PP / m_P1, K_IP / m_P1 (Table 4.3); or k_pp, k_ip in SI
    k_ip_per_mp = 1.0
    p_feedback = "leader"   # or "pcc": the measured PCC export is the controlled variable

    [sync.design]           # instead of k_ps, k_is: design (4.23)-(4.27) on the two-DG model
    omega_0 = 0.96          # [rad/s]
    phi_m_deg = 66.0
    x12_ohm = 6.2832        # the worst pair (largest delay-to-impedance ratio)
    v_v = 400.0             # default [bases] v_v
    m_p = 2e-4              # [rad/s/W]
    m_d = 5.33e-5           # [rad/W]
    c_f = 30.0
    delay_s = 0.03

    [[sync.setpoint]]       # P*_g changes after the contactor closed (4.14)
    after_close_s = 5.0
    dp_g_kw = 4.0           # or p_g_kw (absolute)

The grid's magnitude, frequency and initial phase are the [grid] keys v, f_pu, theta, and m_D the
[gfr] key m_d: they are the plant's, not the leader's. Every mistake raises a ScenarioError naming
the file line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from gridswarm.agents.sync import PowerStep, SyncParams, leader_reaches_all
from gridswarm.agents.sync_design import InfeasibleDesign, PIDesign, TwoDGPlant, design_pi
from gridswarm.scenario.source import Source, Table
from gridswarm.scenario.swarm import parse_swarm

_KEYS = {
    "leader",
    "t_start",
    "k_ps",
    "k_is",
    "angle_unit",
    "clip_pu",
    "phase_tol_deg",
    "freq_tol_hz",
    "volt_tol_pu",
    "hold_s",
    "close_timeout_s",
    "pcc_stale_s",
    "pcc_delay_s",
    "slip_filter_s",
    "k_pp_per_mp",
    "k_ip_per_mp",
    "k_pp",
    "k_ip",
    "p_feedback",
    "k_pv",
    "k_iv",
    "breaker",
    "design",
    "setpoint",
}
_DESIGN_KEYS = {"omega_0", "phi_m_deg", "x12_ohm", "v_v", "v1_v", "v2_v", "m_p", "m_d", "c_f", "delay_s"}
_STEP_KEYS = {"after_close_s", "p_g_kw", "dp_g_kw"}


@dataclass(frozen=True)
class SyncDesign:
    """What [sync.design] asked for and what (4.23)-(4.27) gave."""

    plant: TwoDGPlant
    omega_0: float  # [rad/s]
    phi_m: float  # [rad]
    result: PIDesign


@dataclass(frozen=True)
class SyncSettings:
    leader: str
    params: SyncParams  # the leader's law parameters (gains designed already, if [sync.design])
    pcc_delay_s: float = 0.0  # PCC measurement unit -> leader link delay [s]
    design: SyncDesign | None = None


def _design(src: Source, raw: dict, d: dict, angle_unit: str) -> SyncDesign:
    sec = Table(src, d, "sync.design", _DESIGN_KEYS)
    v_default = raw.get("bases", {}).get("v_v")
    v = sec.num("v_v", v_default, lo=0, lo_open=True, required=v_default is None)
    plant = TwoDGPlant.from_line(
        sec.num("v1_v", v, lo=0, lo_open=True),
        sec.num("v2_v", v, lo=0, lo_open=True),
        sec.num("x12_ohm", lo=0, lo_open=True, required=True),
        sec.num("m_p", lo=0, lo_open=True, required=True),
        sec.num("m_d", 0.0, lo=0),
        sec.num("c_f", lo=0, lo_open=True, required=True),
        sec.num("delay_s", lo=0, required=True),
        angle_unit,
    )
    omega_0 = sec.num("omega_0", lo=0, lo_open=True, required=True)
    phi_m = math.radians(sec.num("phi_m_deg", lo=0, hi=180, lo_open=True, required=True))
    try:
        result = design_pi(plant, omega_0, phi_m)
    except InfeasibleDesign as exc:
        raise sec.err(f"no PI meets this design: {exc}") from None
    return SyncDesign(plant, omega_0, phi_m, result)


def _setpoints(src: Source, steps) -> tuple[PowerStep, ...]:
    if not isinstance(steps, list) or not all(isinstance(s, dict) for s in steps):
        raise src.err("setpoint must be an array of tables [[sync.setpoint]]", "sync", "setpoint")
    out = []
    for i, s in enumerate(steps):
        sec = Table(src, s, "sync.setpoint", _STEP_KEYS, i)
        after = sec.num("after_close_s", lo=0, required=True)
        if ("p_g_kw" in s) == ("dp_g_kw" in s):
            raise sec.err("a set-point step needs exactly one of p_g_kw (absolute) and dp_g_kw (change)")
        p, dp = sec.num("p_g_kw"), sec.num("dp_g_kw")
        out.append(PowerStep(after, None if p is None else 1e3 * p, None if dp is None else 1e3 * dp))
    return tuple(sorted(out, key=lambda s: s.after_close_s))


def parse_sync(src: Source, raw: dict, agents: tuple[str, ...]) -> SyncSettings | None:  # noqa: C901
    """The [sync] section of a scenario whose grid-forming converters are ``agents`` (None without one)."""
    if "sync" not in raw:
        return None
    sync = raw["sync"]
    if not agents:
        raise src.err("re-synchronisation needs grid-forming converters ([gfr])", "sync")
    if "grid" not in raw:
        raise src.err("re-synchronisation needs a main grid behind a breaker ([grid])", "sync")
    sec = Table(src, sync, "sync", _KEYS)
    leader = sync.get("leader", agents[0])
    if leader not in agents:
        raise sec.err(f"leader {leader!r} is not a converter of the case (known: {', '.join(agents)})", "leader")
    angle_unit = sec.choice("angle_unit", "deg", ("deg", "rad"))
    design = None
    if "design" in sync:
        if "k_ps" in sync or "k_is" in sync:
            raise sec.err("give either k_ps and k_is or a [sync.design] table, not both", "k_ps")
        if not isinstance(sync["design"], dict):
            raise sec.err("design must be a table [sync.design]", "design")
        design = _design(src, raw, sync["design"], angle_unit)
        k_ps, k_is = design.result.k_ps, design.result.k_is
    else:
        k_ps = sec.num("k_ps", SyncParams.k_ps, lo=0, lo_open=True)
        k_is = sec.num("k_is", SyncParams.k_is, lo=0)
    volt = sync.get("volt_tol_pu", SyncParams.volt_tol_pu)
    if volt is False:
        volt = None
    elif volt is True:
        raise sec.err("volt_tol_pu must be a number [pu] or false (not checked)", "volt_tol_pu")
    else:
        volt = sec.num("volt_tol_pu", SyncParams.volt_tol_pu, lo=0, lo_open=True)
    if "breaker" in sync and not isinstance(sync["breaker"], str):
        raise sec.err(f"breaker must be the grid contactor's name, got {sync['breaker']!r}", "breaker")
    if ("k_pp" in sync) != ("k_ip" in sync):
        raise sec.err(
            "give both k_pp and k_ip (SI), or neither (then k_pp_per_mp, k_ip_per_mp)",
            "k_pp" if "k_pp" in sync else "k_ip",
        )
    if "k_pp" in sync and ("k_pp_per_mp" in sync or "k_ip_per_mp" in sync):
        raise sec.err(
            "give the power PI either in SI (k_pp, k_ip) or relative to m_P1 (k_pp_per_mp, k_ip_per_mp)", "k_pp"
        )
    t_start = sec.num("t_start", None, lo=0)
    params = SyncParams(
        t_start=t_start,
        k_ps=k_ps,
        k_is=k_is,
        angle_unit=angle_unit,
        clip_pu=sec.num("clip_pu", None, lo=0, lo_open=True),
        phase_tol_deg=sec.num("phase_tol_deg", SyncParams.phase_tol_deg, lo=0, hi=180, lo_open=True),
        freq_tol_hz=sec.num("freq_tol_hz", SyncParams.freq_tol_hz, lo=0, lo_open=True),
        volt_tol_pu=volt,
        hold_s=sec.num("hold_s", SyncParams.hold_s, lo=0),
        close_timeout_s=sec.num("close_timeout_s", SyncParams.close_timeout_s, lo=0, lo_open=True),
        pcc_stale_s=sec.num("pcc_stale_s", SyncParams.pcc_stale_s, lo=0, lo_open=True),
        slip_filter_s=sec.num("slip_filter_s", SyncParams.slip_filter_s, lo=0),
        k_pp_per_mp=sec.num("k_pp_per_mp", SyncParams.k_pp_per_mp, lo=0),
        k_ip_per_mp=sec.num("k_ip_per_mp", SyncParams.k_ip_per_mp, lo=0),
        k_pp=sec.num("k_pp", None, lo=0),
        k_ip=sec.num("k_ip", None, lo=0),
        p_feedback=sec.choice("p_feedback", "leader", ("leader", "pcc")),
        setpoints=_setpoints(src, sync.get("setpoint", [])),
        k_pv=sec.num("k_pv", 0.0, lo=0),
        k_iv=sec.num("k_iv", 0.0, lo=0),
        breaker=sync.get("breaker", "grid"),
    )
    delay = sec.num("pcc_delay_s", 0.0, lo=0)
    if params.pcc_stale_s <= delay:
        raise sec.err(
            f"pcc_stale_s ({params.pcc_stale_s:g} s) must exceed pcc_delay_s ({delay:g} s): every PCC "
            "measurement would arrive stale and the leader could never close",
            "pcc_stale_s",
        )
    # The followers' consensus (4.5) must carry the leader's set point to every converter.
    swarm = parse_swarm(src, raw, agents)
    if swarm is not None and not leader_reaches_all(swarm.graph, leader):
        raise sec.err(
            f"the communication graph has no spanning tree rooted at the sync leader {leader}: "
            "some converters would not follow its frequency set point",
            "leader",
        )
    return SyncSettings(leader, params, delay, design)
