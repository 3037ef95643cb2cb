"""The record of a black start (summary.json ``blackstart``), the same for a launched run and the
in-process reference: what Figures 6.4-6.8 of the thesis show, in numbers.

* ``stages``: one per grid action (a plan step: the switches, the buses it energised and their
  nominal load) and per DG connection (the leader's forced close; a follower's synchronisation
  time from the start of (6.4)-(6.5) to its contactor closing, its frequency peak meanwhile, its P
  peak just after). Each stage ends where the next begins: ``p_served_kw``, ``q_served_kvar`` are
  what the connected DGs serve then (0 while none is), ``end`` the state then: the connected DGs,
  their frequency error and P, Q spread (Section 6.4: after every step the secondary restores 50 Hz
  and the programmed sharing).
* ``final_graph``: the used communication graph (j -> i, a_ij = 1), ``orphans``: powered DGs
  whose chain of "following" does not reach the leader.
* ``messages_by_dg`` and ``messages_by_type``: messages each DG wrote, by the labels of Section
  6.3 ("0u" is the secondary's data, Fig. 6.7), and ``secondary_share_pct`` (Fig. 6.8).

Units: times in s, frequencies in Hz, powers in kW and kVAr, spreads in % of the mean.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable

import numpy as np

from gridswarm.agents.blackstart_messages import LABELS
from gridswarm.bridge import messages as M
from gridswarm.scenario import Scenario

CLOSE_WINDOW_S = 0.5  # a follower's P peak is looked for this long after its close [s]


def bus_ranges(buses: Iterable[int]) -> str:
    """[1, 2, 3, 7, 9, 10] -> "1-3, 7, 9-10"."""
    out: list[list[int]] = []
    for b in sorted(buses):
        if out and b == out[-1][1] + 1:
            out[-1][1] = b
        else:
            out.append([b, b])
    return ", ".join(f"{a}-{b}" if a != b else f"{a}" for a, b in out)


def sections(sc: Scenario) -> list[dict]:
    """Per plan step: the buses it energises (the leader's segment for step 0) and their nominal
    load, from the network's topology with every plan switch open after the blackout."""
    bs = sc.blackstart
    assert bs is not None
    feeder = bs.feeder(sc.needs_system())
    source = [feeder.dg_bus[bs.leader_id]]
    closed = dict.fromkeys(bs.plan.switches, False)
    before: frozenset[int] = frozenset()
    out = []
    for st in bs.plan.steps:
        closed.update(dict.fromkeys(st.switches, True))
        live = feeder.live(closed, source)
        new = sorted(live - before)
        p, q = feeder.load_kw(new)
        out.append(dict(switches=list(st.switches), buses=bus_ranges(new), load_kw=p, load_kvar=q))
        before = live
    return out


def _spread_pct(x: np.ndarray) -> float | None:
    return float(np.ptp(x) / abs(x.mean()) * 100) if x.size > 1 and x.mean() != 0 else None


def blackstart_summary(  # noqa: C901
    sc: Scenario,
    statuses: list[M.BlackStartStatus],
    dso: list[M.DsoStatus],
    trace: dict[str, list[M.Meas]],
    outs: Iterable[M.AgentOut],
    switches: list[tuple[float, dict[str, bool]]],
    lost: list[str] = (),
) -> dict:
    """``statuses``, ``dso``: every agent's and the DSO's status messages in order; ``trace``: every
    converter's measurements of every period; ``outs``: what every agent sent; ``switches``: the
    plan's switch states as the plant reported them at the start of a period, (t, state) on every
    change (a switch first reported closed at t_k was operated at t_k - T_s, in the period before);
    ``lost``: the agents (and "dso") whose process died during the run."""
    bs = sc.blackstart
    assert bs is not None
    base = sc.needs_system().bases
    s_kw, f_b = base.s_va / 1e3, base.f_hz
    omega_ref = sc.needs_swarm().secondary.omega_ref
    names = list(bs.agents)
    statuses = sorted(statuses, key=lambda s: s.t)  # stable: each agent's own order is kept
    dso = sorted(dso, key=lambda s: s.t)
    trace = {dg: sorted(ms, key=lambda m: m.seq) for dg, ms in trace.items()}
    first: dict[tuple[str, str], float] = {}
    last: dict[str, M.BlackStartStatus] = {}
    for s in statuses:
        first.setdefault((s.src, s.phase), s.t)
        last[s.src] = s
    final = dso[-1] if dso else None

    period_s = sc.needs_swarm().plant.period_s
    closed_at: dict[str, float] = {}
    for t, state in switches:
        for name, on in state.items():
            if on and name not in closed_at:
                closed_at[name] = round(max(t - period_s, 0.0), 9)
    events: list[tuple[float, dict]] = []
    for i, sec in enumerate(sections(sc)):
        if sec["switches"] and all(s in closed_at for s in sec["switches"]):
            t = max(closed_at[s] for s in sec["switches"])
            action = f"step {i}: close {', '.join(sec['switches'])}"
            events.append((t, dict(action=action, section=sec["buses"], section_load_kw=sec["load_kw"])))
    times = {dg: np.array([m.t for m in trace.get(dg, [])]) for dg in names}
    for dg in names:
        if (dg, "BLACK_START") in first:
            events.append((first[dg, "BLACK_START"], dict(action=f"{dg}: black start, forced close", dg_connected=dg)))
        t_close = first.get((dg, "CONNECTED")) if dg != bs.leader else None
        if t_close is None:
            continue
        row: dict = dict(action=f"{dg} connected", dg_connected=dg)
        t_sel, t_sync = first.get((dg, "SELECTED")), first.get((dg, "SYNCING"))
        row["sync_time_s"] = round(t_close - t_sync, 9) if t_sync is not None else None  # no float residue
        ms = trace.get(dg, [])
        if ms and t_sel is not None:
            f = np.array([m.freq for m in ms])
            p = np.array([m.p_f for m in ms])
            t_dg = times[dg]
            syncing = (t_dg >= t_sel) & (t_dg <= t_close)
            after = (t_dg >= t_close) & (t_dg <= t_close + CLOSE_WINDOW_S)
            row["max_freq_hz"] = float(f[syncing].max() * f_b) if syncing.any() else None
            row["close_peak_p_kw"] = float(np.abs(p[after]).max() * s_kw) if after.any() else None
        events.append((t_close, row))
    events.sort(key=lambda e: e[0])

    t_end = max((float(t[-1]) for t in times.values() if t.size), default=0.0)
    stages = []
    for n, (t, row) in enumerate(events):
        t_next = events[n + 1][0] if n + 1 < len(events) else t_end + 1e-9
        stage = dict(t_s=t, **row)
        before_next = []  # each DG's last measurement before the next stage
        for dg in names:
            k = int(np.searchsorted(times[dg], t_next, side="left")) - 1
            if k >= 0 and times[dg][k] >= t:
                before_next.append(trace[dg][k])
        ms = [m for m in before_next if m.pcc_closed]  # the connected DGs'
        p = np.array([m.p_f for m in ms]) * s_kw
        q = np.array([m.q_f for m in ms]) * s_kw
        stage.update(p_served_kw=float(p.sum()), q_served_kvar=float(q.sum()))
        stage["end"] = dict(
            t_s=max((m.t for m in before_next), default=t),
            connected=[m.dg for m in ms],
            freq_error_hz=float(max(abs(m.freq - omega_ref) for m in ms) * f_b) if ms else None,
            p_spread_pct=_spread_pct(p),
            q_spread_pct=_spread_pct(q),
        )
        stages.append(stage)

    by_dg: dict[str, Counter] = {dg: Counter() for dg in names}
    forwarded: dict[str, Counter] = {dg: Counter() for dg in names}
    for out in outs:
        if out.src not in by_dg:
            continue
        me = names.index(out.src) + 1
        for m in out.msgs:
            own = getattr(m, "origin", me) == me
            (by_dg if own else forwarded)[out.src][m.LABEL] += 1
    totals: Counter = Counter()
    for c in by_dg.values():
        totals.update(c)
    secondary = {dg: by_dg[dg]["0u"] for dg in names}
    n_sec = sum(secondary.values())
    alive = {dg: s for dg, s in last.items() if dg not in lost}
    graph = [[s.following, dg] for dg, s in alive.items() if s.following and s.following not in lost]
    connected = sorted(dg for dg, s in last.items() if s.phase == "CONNECTED")
    return dict(
        switch_times_s={s: closed_at.get(s) for s in bs.plan.switches},
        completed=bool(final is not None and final.ended and not final.not_restored),
        t_complete_s=next((s.t for s in dso if s.ended), None),
        dso_state=final.state if final is not None else None,
        connected=connected,
        connection_order=[r["dg_connected"] for _, r in events if r.get("dg_connected")],
        not_restored=[names[k - 1] for k in final.not_restored] if final is not None else [],
        processes_lost=sorted(lost),
        stages=stages,
        final_graph=sorted(graph, key=lambda e: names.index(e[1])),
        orphans=orphans(bs.leader, alive),
        messages_by_type=dict(sorted(totals.items(), key=lambda kv: label_order(kv[0]))),
        messages_by_dg={dg: dict(sorted(c.items(), key=lambda kv: label_order(kv[0]))) for dg, c in by_dg.items()},
        forwarded_by_dg={dg: dict(c) for dg, c in forwarded.items() if c},
        secondary_messages=secondary,
        secondary_share_pct={dg: (100.0 * n / n_sec if n_sec else 0.0) for dg, n in secondary.items()},
    )


def label_order(label: str) -> tuple:
    return (LABELS.index(label), "") if label in LABELS else (len(LABELS), label)


def orphans(leader: str, last: dict[str, M.BlackStartStatus]) -> list[str]:
    """Powered followers whose chain of "following" does not end at the leader (in the final states
    ``last`` of the agents still in the run)."""
    out = []
    for dg, s in last.items():
        if dg == leader or not s.powered:
            continue
        j, hops = dg, 0
        while j is not None and j != leader and hops <= len(last):
            nxt = last.get(j)
            j, hops = (nxt.following if nxt is not None else None), hops + 1
        if j != leader:
            out.append(dg)
    return sorted(out)
