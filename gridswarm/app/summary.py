"""The summary of a run (summary.json), the same for a launched run and the in-process reference.

Errors at the end of the run: the frequency against omega_ref [pu and Hz], the spread of m_P P and
of n_Q Q (the sharing rules of Section 2.7) [pu] and how far the worst converter is from its share
[kW, kvar], the |v| spread [pu]; messages per link; deadline misses and
refused set points; the end-to-end lag the roles measured (wall clock, never an input of a law)
and, in realtime, whether the run was degraded by it; the health verdict on the physics
(gridswarm/app/health.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gridswarm.agents.dispatch import balance_tolerance, centralised
from gridswarm.agents.sync import SyncState
from gridswarm.agents.sync_design import close_transient, peak_deviation, sync_time
from gridswarm.app.blackstart_report import blackstart_summary
from gridswarm.app.health import HealthWatch
from gridswarm.bridge import messages as M
from gridswarm.scenario import Scenario


@dataclass
class Observed:
    """What a run showed of itself: the newest measurement per converter, the plant clock's
    health, the link counters; filled by the launcher from the traffic or by the reference."""

    t: float = 0.0  # [s] sim time reached
    rtf: float = 0.0
    deadline_misses: int = 0
    late_max_s: float = 0.0
    refused: int = 0
    refused_by_dg: dict[str, int] = field(default_factory=dict)  # the same per converter (else the plant's counters)
    meas: dict[str, M.Meas] = field(default_factory=dict)
    links: list[M.LinkState] = field(default_factory=list)
    dispatch: list[M.DispatchStatus] = field(default_factory=list)  # the agents' dispatch progress, in order
    sync: list[M.SyncStatus] = field(default_factory=list)  # the sync leader's mode, every period
    pcc: list[M.Pcc] = field(default_factory=list)  # the grid breaker's measurement, every period
    series: dict[str, list[tuple[float, float, float, float]]] = field(default_factory=dict)  # dg: (t, P, Q, f)
    refused_closes: int = 0  # close requests the DSO or the plant turned down
    before_change: dict[int, dict[str, M.Meas]] = field(default_factory=dict)  # seq: the period before a change
    blackstart: list[M.BlackStartStatus] = field(default_factory=list)  # the agents' protocol states, in order
    dso: list[M.DsoStatus] = field(default_factory=list)  # the DSO's plan states, in order
    trace: dict[str, list[M.Meas]] = field(default_factory=dict)  # black start: every period's measurements
    outs: list[M.AgentOut] = field(default_factory=list)  # black start: what the agents sent (with messages)
    switches: list[tuple[float, dict[str, bool]]] = field(default_factory=list)  # black start: (t, state) on change
    lost: list[str] = field(default_factory=list)  # the agents (and "dso") whose process died during the run
    counters: dict[str, dict] = field(default_factory=dict)  # "plant/plant", "agent/DG1", ...: the role's counters
    scale: float = 1.0  # realtime: sim seconds per wall second
    health: HealthWatch | None = None  # fed every measurement (None: nothing was seen)


def summary(sc: Scenario, seen: Observed, mode: str, seed: int, wall_s: float, files: list[str]) -> dict:
    swarm, base = sc.needs_swarm(), sc.needs_system().bases
    meas = [seen.meas[dg] for dg in swarm.agents if dg in seen.meas]
    f = np.array([m.freq for m in meas])
    v = np.array([m.v for m in meas])
    f_err = float(np.max(np.abs(f - swarm.secondary.omega_ref))) if f.size else None
    p_err, p_kw = sharing_error(np.array([m.m_p for m in meas]), np.array([m.p_f for m in meas]))
    q_err, q_kvar = sharing_error(np.array([m.n_q for m in meas]), np.array([m.q_f for m in meas]))
    return dict(
        scenario=sc.name,
        mode=mode,
        seed=seed,
        sim_s=seen.t,
        wall_s=wall_s,
        freq_error_pu=f_err,
        freq_error_hz=f_err * base.f_hz if f_err is not None else None,
        p_sharing_error_pu=p_err,
        p_sharing_error_kw=p_kw * base.s_va / 1e3 if p_kw is not None else None,
        q_sharing_error_pu=q_err,
        q_sharing_error_kvar=q_kvar * base.s_va / 1e3 if q_kvar is not None else None,
        v_spread_pu=float(np.ptp(v)) if v.size else None,
        final={m.dg: dict(freq_pu=m.freq, p_pu=m.p_f, q_pu=m.q_f, v_pu=m.v) for m in meas},
        links=[dict(src=s.src, dst=s.dst, sent=s.sent, delivered=s.delivered, dropped=s.dropped) for s in seen.links],
        deadline_misses=seen.deadline_misses,
        late_max_s=seen.late_max_s,
        refused_setpoints=seen.refused,
        **lag_summary(sc, seen, mode),
        health=health_summary(sc, seen),
        files=files,
        **({"dispatch": dispatch_summary(sc, seen)} if sc.dispatch is not None else {}),
        **({"sync": sync_summary(sc, seen)} if sc.sync is not None else {}),
        **({"blackstart": black_start(sc, seen)} if sc.blackstart is not None else {}),
    )


def sharing_error(droop: np.ndarray, x: np.ndarray) -> tuple[float | None, float | None]:
    """The sharing rule m_i x_i = m_j x_j (m_P P, n_Q Q; Section 2.7) at the end of a run: the
    largest |m_i x_i - mean(m x)| [pu of frequency or voltage], and the largest distance of a
    converter's x from its share, |m_i x_i - mean(m x)| / m_i [pu of power] (None: no converter
    measured, or a droop of 0, which shares nothing)."""
    if not x.size:
        return None, None
    dev = np.abs(droop * x - np.mean(droop * x))
    return float(dev.max()), (float(np.max(dev / droop)) if np.all(droop > 0) else None)


def lag_summary(sc: Scenario, seen: Observed, mode: str) -> dict:
    """``lag``: the measurement age at the agents (the worst agent's p50, p99 and max, and each
    agent's), the set-point age at the plant [wall s] and the link delay, configured and achieved
    [sim s], from the roles' "stopped" counters (None where a role did not report); ``rejected``:
    what the receivers dropped as implausible (agents per sender, the bridge per sender) or sent to
    an agent that had left, the measurements the agents dropped as stale, the set points the plant
    refused (per converter; for their age). ``degraded`` (realtime only; ``degraded_why`` says why): an age's p99
    above one control period of wall time (T_s / scale), the link delay's p99 above the largest
    configured delay plus one period, deadline misses, or set points refused for their age."""
    agents = {dg: seen.counters[f"agent/{dg}"] for dg in sc.needs_swarm().agents if f"agent/{dg}" in seen.counters}
    ages = {dg: c.get("meas_age_s") or {} for dg, c in agents.items()}
    worst = lambda key: max((a[key] for a in ages.values() if a.get(key) is not None), default=None)
    plant, bridge = seen.counters.get("plant/plant", {}), seen.counters.get("bridge/bridge", {})
    sp = plant.get("setpoint_age_s") or {}
    link = bridge.get("link_delay_s") or {}
    achieved = link.get("achieved") or {}
    lag = dict(
        meas_age_at_agent_s=dict(p50=worst("p50"), p99=worst("p99"), max=worst("max"), per_agent=ages),
        setpoint_age_at_plant_s={k: sp.get(k) for k in ("p50", "p99", "max")},
        link_delay_s=dict(
            configured=link.get("configured"),
            configured_max=link.get("configured_max"),
            achieved_p50=achieved.get("p50"),
            achieved_p99=achieved.get("p99"),
            achieved_max=achieved.get("max"),
        ),
    )
    rejected = dict(
        by_agents={dg: c.get("implausible", {}) for dg, c in agents.items()},
        by_bridge=bridge.get("implausible", {}),
        excess_msgs=bridge.get("excess", {}),
        to_dead=bridge.get("to_dead"),
        stale_meas={dg: c.get("stale") for dg, c in agents.items()},
        setpoints_by_dg=plant.get("refused"),
        refused_late=plant.get("refused_late"),
    )
    why = degraded_why(sc, seen, lag, plant) if mode == "realtime" else []
    return dict(lag=lag, rejected=rejected, degraded=bool(why), degraded_why=why)


def health_summary(sc: Scenario, seen: Observed) -> dict:
    """``health``: the verdict of the watch on the physics (HealthWatch.verdict); the set points
    refused for their age (realtime) are the lag's, not the physics'."""
    watch = seen.health if seen.health is not None else HealthWatch.of(sc)
    plant = seen.counters.get("plant/plant", {})
    return watch.verdict(seen.refused - (plant.get("refused_late") or 0), seen.refused_by_dg or plant.get("refused"))


def degraded_why(sc: Scenario, seen: Observed, lag: dict, plant: dict) -> list[str]:
    swarm = sc.needs_swarm()
    period_wall = swarm.plant.period_s / seen.scale
    why = []
    for name in ("meas_age_at_agent_s", "setpoint_age_at_plant_s"):
        p99 = lag[name]["p99"]
        if p99 is not None and p99 > period_wall:
            why.append(f"{name} p99 = {p99:g} s > one control period ({period_wall:g} s)")
    link = lag["link_delay_s"]
    if link["achieved_p99"] is not None and link["achieved_p99"] > link["configured_max"] + swarm.plant.period_s:
        why.append(
            f"link delay p99 = {link['achieved_p99']:g} s > the largest configured one + one period "
            f"({link['configured_max']:g} + {swarm.plant.period_s:g} s)"
        )
    if seen.deadline_misses:
        why.append(f"{seen.deadline_misses} deadline misses")
    if plant.get("refused_late"):
        why.append(f"{plant['refused_late']} set points refused for their age")
    return why


def black_start(sc: Scenario, seen: Observed) -> dict:
    return blackstart_summary(sc, seen.blackstart, seen.dso, seen.trace, seen.outs, seen.switches, seen.lost)


def settling(sc: Scenario, meas: list[list[M.Meas]]) -> dict:
    """After the last scenario event: when the frequency error, the m_P P spread and the n_Q Q
    spread come back and stay within 1 % of their peaks [s after the event], and the peaks [pu]."""
    swarm = sc.needs_swarm()
    t = np.array([ms[0].t for ms in meas])
    events = [e.t for e in sc.events if e.t < t[-1]]
    t_ev = events[-1] if events else 0.0
    sel = t >= t_ev
    arr = lambda f: np.array([[f(m) for m in ms] for ms in meas])[sel]
    series = dict(
        freq=np.max(np.abs(arr(lambda m: m.freq) - swarm.secondary.omega_ref), axis=1),
        p_sharing=np.ptp(arr(lambda m: m.m_p * m.p_f), axis=1),
        q_sharing=np.ptp(arr(lambda m: m.n_q * m.q_f), axis=1),
    )
    out: dict = {"after_event_s": t_ev}
    for name, e in series.items():
        peak = float(e.max())
        above = np.flatnonzero(e > 0.01 * peak)
        out[name] = dict(
            peak_pu=peak, settle_1pct_s=float(t[sel][above[-1]] - t_ev) if above.size else 0.0, final_pu=float(e[-1])
        )
    return out


def dispatch_summary(sc: Scenario, seen: Observed) -> dict:
    """The tertiary layer of a run: how many dispatch runs started; of the last one, its iterations,
    the messages sent in all of them, its balance (:func:`balance_verdict`); ``not_balanced``: the
    finished runs whose status is not "balanced"; the cost of the final operating point (measured P,
    the costs then in force) against the centralised re-dispatch of the same total ("optimal"); and
    how the hierarchy settles between changes, with one row per run (:func:`between_changes`)."""
    d = sc.dispatch
    base_mw = sc.needs_system().bases.s_va / 1e6
    settled = between_changes(sc, seen)
    rounds = settled["rounds"]
    last = rounds[-1] if rounds else dict(balance_verdict(d.names, 0.0, []), run=-1)
    final = {s.src: s for s in seen.dispatch if s.run == last["run"]}
    costs = d.costs_at(seen.t)
    p = np.array([seen.meas[n].p_f * base_mw if n in seen.meas else np.nan for n in d.names])
    ok = np.isfinite(p).all()
    return dict(
        runs=last["run"] + 1,
        completed=last["status"] != "running",
        iterations=max((s.k for s in final.values()), default=0),
        messages=sum(s.sent for s in final.values()),
        status=last["status"],
        balanced=last["status"] == "balanced",
        demand_mw=last["demand_mw"],
        e_bal_mw=last["e_bal_mw"],
        balance_tolerance_mw=balance_tolerance(len(d.names), d.params.eps_p),
        not_balanced=[r["run"] for r in rounds if r["status"] not in ("balanced", "running")],
        p_star_mw={n: s.p_mw for n, s in final.items()},
        lambda_v={n: s.lam_v for n, s in final.items()},
        final_cost_per_h=float(costs.total_cost(p)) if ok else None,
        optimal_cost_per_h=float(centralised(costs, float(p.sum())).cost_per_h) if ok else None,
        **settled,
    )


def balance_verdict(names: list[str], tol_mw: float, statuses: list[M.DispatchStatus]) -> dict:
    """The balance of one dispatch run from its agents' statuses in arrival order: ``demand_mw``, the
    demand it started from (the sum of the measured P_i the agents started from, P*_i(0) (5.20) in
    their statuses at k = 0) [MW]; e_bal = sum P* at the end of the run - that demand [MW]; and its
    ``status``: "balanced" (every agent converged, |e_bal| <= ``tol_mw``), "unbalanced", "not
    converged" (an agent stopped at k_max), "running" (not done when the plant run ended) or "no
    start" (an agent's k = 0 status is missing: the demand is unknown)."""
    first = {s.src: s for s in reversed(statuses)}
    final = {s.src: s for s in statuses}
    if set(final) != set(names) or not all(s.done for s in final.values()):
        return dict(status="running", demand_mw=None, e_bal_mw=None)
    if any(s.k != 0 for s in first.values()):
        return dict(status="no start", demand_mw=None, e_bal_mw=None)
    demand = float(sum(s.p_mw for s in first.values()))
    e_bal = float(sum(s.p_mw for s in final.values())) - demand
    balanced = "balanced" if abs(e_bal) <= tol_mw else "unbalanced"
    return dict(
        status=balanced if all(s.converged for s in final.values()) else "not converged",
        demand_mw=demand,
        e_bal_mw=e_bal,
    )


def change_periods(sc: Scenario) -> dict[int, float]:
    """The period just before each change a dispatch study makes (a load step, new costs, a dispatch
    run), by period index: {seq: the change's time [s]}."""
    d, ts = sc.dispatch, sc.needs_swarm().plant.period_s
    times = {e.t for e in sc.events} | {t for t, _ in d.cost_changes}
    n = 0
    while d.start_s + n * d.period_s < sc.run.duration:
        times.add(d.start_s + n * d.period_s)
        n += 1
    return {int(round(t / ts)) - 1: t for t in sorted(times) if t > 0}


def between_changes(sc: Scenario, seen: Observed) -> dict:
    """How well the hierarchy settles between changes (Section 5.3.2): just before each change, the
    largest frequency error [pu] over the converters and the cost of the operating point against the
    centralised re-dispatch of the same total at the costs then in force (the "Optimal Cost" curve
    of Figs. 5.8 and 5.10). The worst of each, and the change after which it came; then, per
    dispatch run, :func:`dispatch_rounds`."""
    d, omega_ref = sc.dispatch, sc.needs_swarm().secondary.omega_ref
    worst_f, worst_c = (0.0, None), (0.0, None)
    rows = 0
    times = change_periods(sc)
    for seq in sorted(seen.before_change):
        meas = seen.before_change[seq]
        if set(meas) != set(d.names):
            continue
        t = times.get(seq, (seq + 1) * sc.needs_swarm().plant.period_s)
        err = max(abs(meas[n].freq - omega_ref) for n in d.names)
        gap = cost_gap(sc, meas, t)[2]
        worst_f = max(worst_f, (err, t), key=lambda x: x[0])
        worst_c = max(worst_c, (gap, t), key=lambda x: x[0])
        rows += 1
    rounds = dispatch_rounds(sc, seen)
    tracked = [r for r in rounds if r["p_tracking_mw"]]
    return dict(
        changes_checked=rows,
        worst_freq_error_before_change_pu=worst_f[0],
        worst_freq_error_before_s=worst_f[1],
        worst_cost_gap_before_change=worst_c[0],
        worst_cost_gap_before_s=worst_c[1],
        worst_p_tracking_mw={n: max(abs(r["p_tracking_mw"][n]) for r in tracked) for n in d.names} if tracked else None,
        worst_freq_error_before_dispatch_pu=max(
            (r["freq_error_before_next_pu"] for r in rounds if r["freq_error_before_next_pu"] is not None), default=None
        ),
        rounds=rounds,
    )


def cost_gap(sc: Scenario, meas: dict[str, M.Meas], t: float) -> tuple[float, float, float]:
    """(cost [$/h], optimum [$/h], relative gap) of the measured P at the costs in force at ``t``
    against the centralised dispatch of the same total."""
    d, base_mw = sc.dispatch, sc.needs_system().bases.s_va / 1e6
    p = np.array([meas[n].p_f * base_mw for n in d.names])
    costs = d.costs_at(t - 1e-6)
    opt = centralised(costs, float(p.sum())).cost_per_h
    cost = costs.total_cost(p)
    return float(cost), float(opt), float((cost - opt) / opt) if opt > 0 else 0.0


def dispatch_rounds(sc: Scenario, seen: Observed) -> list[dict]:
    """The plant-coupled results of Chapter 5, one row per dispatch run ``run``: its balance
    (:func:`balance_verdict`); when it started and when the last agent was done [s]; the set points
    P^ref,T_i it handed to the incremental secondary [MW]; then, in the period just before the first
    change after it is done (a load step, new costs or the next run: the load is still the one the
    run dispatched, up to a step at its own start), the largest frequency error [pu], each DG's
    tracking error P_i - P^ref,T_i [MW] (what the secondary shares: the dispatch moves the losses,
    and a load step at the run's start is not in its total) and the cost against the optimum; and
    the largest frequency error [pu] just before the next run starts."""
    d, omega_ref = sc.dispatch, sc.needs_swarm().secondary.omega_ref
    times = change_periods(sc)
    before = sorted(
        (times[q], q) for q in seen.before_change if q in times and set(seen.before_change[q]) == set(d.names)
    )
    tol = balance_tolerance(len(d.names), d.params.eps_p)
    by_run: dict[int, list[M.DispatchStatus]] = {}
    for s in seen.dispatch:
        by_run.setdefault(s.run, []).append(s)
    rows = []
    for run, statuses in sorted(by_run.items()):
        first: dict[str, M.DispatchStatus] = {}
        for s in statuses:
            if s.done:
                first.setdefault(s.src, s)
        t_start = d.start_s + run * d.period_s
        t_done = max(s.t for s in first.values()) if set(first) == set(d.names) else None
        check = next(((t, q) for t, q in before if t_done is not None and t > t_done), None)
        nxt = next((q for t, q in before if abs(t - (t_start + d.period_s)) < 1e-9), None)
        row: dict = dict(
            run=run,
            **balance_verdict(d.names, tol, statuses),
            t_start_s=t_start,
            t_done_s=t_done,
            converged=bool(first) and all(s.converged for s in first.values()),
            setpoints_mw={n: s.p_mw for n, s in first.items()},
            checked_at_s=None,
            freq_error_at_check_pu=None,
            p_tracking_mw={},
            cost_per_h=None,
            optimal_cost_per_h=None,
            cost_gap=None,
            freq_error_before_next_pu=None,
        )
        if check is not None:
            meas = seen.before_change[check[1]]
            base_mw = sc.needs_system().bases.s_va / 1e6
            cost, opt, gap = cost_gap(sc, meas, check[0])
            row.update(
                checked_at_s=check[0],
                freq_error_at_check_pu=max(abs(m.freq - omega_ref) for m in meas.values()),
                p_tracking_mw={n: meas[n].p_f * base_mw - first[n].p_mw for n in d.names},
                cost_per_h=cost,
                optimal_cost_per_h=opt,
                cost_gap=gap,
            )
        if nxt is not None:
            row["freq_error_before_next_pu"] = max(abs(m.freq - omega_ref) for m in seen.before_change[nxt].values())
        rows.append(row)
    return rows


def sync_summary(sc: Scenario, seen: Observed) -> dict:
    """The re-synchronisation of a run (Chapter 4): when the leader began to synchronise and when
    the grid breaker closed [s]; the synchronisation time (|theta_diff| below 2 deg for good,
    Section 4.4.1) [s]; the peak deviation of the converters' P during the synchronisation [pu and
    kW] (the thesis's peak P_12 of the two-DG case); the largest P, Q [pu and kW, kvar] and
    frequency [Hz] steps within 1 s of the close; the close requests turned down."""
    s_kw = sc.needs_system().bases.s_va / 1e3
    start = next((s.t for s in seen.sync if s.state >= SyncState.SYNCHRONISING), None)
    close = next((p.t for p in seen.pcc if p.closed), None)
    t = np.array([p.t for p in seen.pcc])
    theta = np.array([p.theta_diff for p in seen.pcc])
    out: dict = dict(
        t_sync_start_s=start,
        t_close_s=close,
        sync_time_s=None,
        peak_p12_pu=None,
        peak_p12_kw=None,
        close_dp_pu=None,
        close_dp_kw=None,
        close_dq_pu=None,
        close_dq_kvar=None,
        close_df_hz=None,
        refused_closes=seen.refused_closes,
    )
    if start is not None and t.size:
        before = t <= (close if close is not None else t[-1])
        st = sync_time(t[before], theta[before], 2.0, start)
        out["sync_time_s"] = None if math.isinf(st) else st
    names = [dg for dg in sc.needs_swarm().agents if seen.series.get(dg)]
    if start is not None and names:
        ts = np.array([r[0] for r in seen.series[names[0]]])
        cols = [np.array([[r[k] for r in seen.series[dg]] for dg in names]).T for k in (1, 2, 3)]
        peak = peak_deviation(ts, cols[0], start, close)
        out.update(peak_p12_pu=peak, peak_p12_kw=peak * s_kw)
        if close is not None and ts[0] < close:
            ct = close_transient(ts, close, cols[0], cols[1], cols[2] * sc.needs_system().bases.f_hz)
            out.update(
                close_dp_pu=ct.dp,
                close_dp_kw=ct.dp * s_kw,
                close_dq_pu=ct.dq,
                close_dq_kvar=ct.dq * s_kw,
                close_df_hz=ct.df,
            )
    return out
