"""Offline economic-dispatch benchmark (thesis Section 5.3.1, Tables 5.2-5.3, Figures 5.4-5.7).

Runs the centralised optimum and the four consensus algorithms side by side, agent by agent, on
the event-driven link emulator of the bridge (per-link delays):

* "triggered_icost" ("T. icost"): the proposed ED (5.24)-(5.25), :class:`IcostAgent`;
* "icost": its non-triggered form (5.23), updated every T_s, :class:`IcostPeriodicAgent`;
* "triggered_ref" ("T. ref."): Yang et al. (2013) with the same wait-for-all rule, :class:`RefAgent`;
* "ref" ("ref."): Yang et al. (2013) updated every T_s, :class:`RefPeriodicAgent`.

Triggered runs are message-driven: simulated time jumps to the next message due, so that a run of
K iterations on links of delay tau takes K max tau of (simulated) wall-clock time. Non-triggered
runs step every T_s, deliver what is due and stop when the state has been stationary for one
second (converged), when a price leaves the plausible range by far (diverged) or at the horizon.

Every run starts from the same operating point (:func:`start_of`) and gets a status: "balanced"
(converged, |e_bal| within :func:`balance_tolerance`), "unbalanced", "not converged" or "diverged".
The runs that keep the demand by construction (:func:`must_balance`: "T. icost" with limits
"carry", "T. ref.") decide :func:`exit_code`; the others' status is a finding (the drift of the
non-triggered variants is the thesis's own result, Table 5.3).

    run("ed_4dg_benchmark")                   -> the dict of the module's JSON contract
    format_table(result)                      -> Table 5.3 side by side, for the terminal
    exit_code(result)                         -> 0, or 1 if a run that must balance did not
    bench()                                   -> the 100-agent timing benchmark
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterable
from pathlib import Path
from typing import NamedTuple

import numpy as np

from gridswarm.agents.dispatch import (
    Costs,
    EdMsg,
    EdParams,
    RefMsg,
    auto_gamma,
    balance_tolerance,
    centralised,
    gamma_bounds,
    iteration_eigs,
)
from gridswarm.agents.graph import CommGraph, ring
from gridswarm.app.progress import Progress
from gridswarm.bridge.links import LinkEmulator
from gridswarm.errors import InputError
from gridswarm.scenario import Scenario, load_scenario
from gridswarm.scenario.dispatch import DispatchSettings
from gridswarm.scenario.swarm import LinkParams, Links

ALGORITHMS = ("triggered_icost", "icost", "triggered_ref", "ref")
LABELS = {
    "centralised": "Centralised",
    "triggered_icost": "Triggered icost",
    "icost": "icost",
    "triggered_ref": "Triggered ref.",
    "ref": "ref.",
}
RUN_ID = 1
STATUSES = ("balanced", "unbalanced", "not converged", "diverged")
START_RULES = {
    "p0_mw": "the p0_mw column",
    "balanced_share": "the equal share of demand_mw within the limits",
    "power_flow": "the converters' P in the power flow",
}
STATIONARY_S = 1.0  # a non-triggered run has converged when nothing moved by tolerance for this long [s]
RECORD_S = 0.01  # sampling of the non-triggered time series [s]


class Series(NamedTuple):
    """Time series of one run: t [s], P*_i [MW] and lambda_v,i [$/MWh] (rows: samples)."""

    t: np.ndarray
    p: np.ndarray
    lam: np.ndarray


class Outcome(NamedTuple):
    algorithm: str
    delay_s: float
    p: np.ndarray  # final P*_i [MW]
    lam: np.ndarray  # final lambda_v,i [$/MWh]
    iterations: int  # triggered: K (max over agents); non-triggered: periods until converged / stop
    messages: int  # link deliveries (one per message per directed link)
    broadcasts: int  # messages sent (each goes to every out-neighbour)
    converged: bool
    diverged: bool
    t_converged: float | None  # simulated time at which the last agent stopped / the run settled [s]
    series: Series | None
    compute_s: float  # real time of the run [s]


def _links(delay_s: float | Links) -> Links:
    return delay_s if isinstance(delay_s, Links) else Links(default=LinkParams(delay_s=float(delay_s)))


def _edges(s: DispatchSettings) -> list[tuple[str, str]]:
    return [(a, b) for a, b, _ in s.graph.edges]


def run_triggered(
    s: DispatchSettings, algorithm: str, delay_s: float | Links, p0_mw, seed: int = 0, record: bool = True
) -> Outcome:
    """One triggered run ("triggered_icost" or "triggered_ref") from the operating point ``p0_mw``."""
    t_wall = time.perf_counter()
    make = {"triggered_icost": s.icost_agent, "triggered_ref": s.ref_agent}[algorithm]
    names = s.names
    agents = [make(n) for n in names]
    by_name = dict(zip(names, agents))
    emu = LinkEmulator(_links(delay_s), _edges(s), seed)
    rec = _Recorder(agents) if record else None
    t, delivered = 0.0, 0
    for n, a, p in zip(names, agents, p0_mw):
        for m in a.start(RUN_ID, p):
            emu.send(n, t, m)
    if rec:
        rec.snap(t)
    t_done = None
    pending = len(agents)
    while (t_next := emu.next_due()) is not None:
        t = t_next
        for due in emu.due(t):
            delivered += 1
            a = by_name[due.dst]
            was_done = a.done
            for m in a.receive(due.msg):
                emu.send(due.dst, t, m)
            if a.done and not was_done:
                pending -= 1
        if rec:
            rec.snap(t)
        if pending == 0 and t_done is None:
            t_done = t
    if t_done is None and all(a.done for a in agents):  # agents with no in-neighbour stop at start
        t_done = 0.0
    p = np.array([a.p for a in agents])
    lam = np.array([a.lam_v for a in agents])
    return Outcome(
        algorithm,
        _delay_of(delay_s),
        p,
        lam,
        max(a.k for a in agents),
        delivered,
        sum(a.sent for a in agents),
        all(a.converged for a in agents),
        False,
        t_done,
        rec.series() if rec else None,
        time.perf_counter() - t_wall,
    )


def run_periodic(  # noqa: C901
    s: DispatchSettings,
    algorithm: str,
    delay_s: float | Links,
    p0_mw,
    seed: int = 0,
    record: bool = True,
    horizon_s: float | None = None,
) -> Outcome:
    """One non-triggered run ("icost" or "ref"), every T_s = ``s.sample_s`` up to the horizon."""
    t_wall = time.perf_counter()
    make = {"icost": s.icost_periodic_agent, "ref": s.ref_periodic_agent}[algorithm]
    names = s.names
    agents = [make(n) for n in names]
    by_name = dict(zip(names, agents))
    emu = LinkEmulator(_links(delay_s), _edges(s), seed)
    for a, p in zip(agents, p0_mw):
        a.start(RUN_ID, p)
    if s.buffer == "initial_value":  # pre-load every hold with the sender's initial value
        for n, a in zip(names, agents):
            first = EdMsg(n, RUN_ID, -1, 0, a.lam_v) if algorithm == "icost" else RefMsg(n, RUN_ID, -1, a.lam_v, 0.0)
            for d in s.graph.out_neighbours(n):
                by_name[d].receive(first)
    ts = s.sample_s
    horizon = s.horizon_s if horizon_s is None else horizon_s
    steps = int(round(horizon / ts))
    every_rec = max(1, int(round(RECORD_S / ts)))
    every_chk = max(1, int(round(0.1 / ts)))
    window = max(1, int(round(STATIONARY_S / (every_chk * ts))))
    lam_lo = float(np.min(s.costs.marginal(s.costs.p_min)))
    lam_hi = float(np.max(s.costs.marginal(s.costs.p_max)))
    far = 10.0 * (lam_hi - lam_lo + 1.0)
    tol = s.params.eps_p
    rec = _Recorder(agents) if record else None
    envelopes: list[tuple[np.ndarray, np.ndarray]] = []  # (min, max) of (P, lambda) per check interval
    lo = hi = None
    delivered = sent = 0
    converged = diverged = False
    t_conv = None
    k = 0
    mid = 0.5 * (lam_lo + lam_hi)
    t_min = max(_max_delay(delay_s), ts)
    for k in range(steps + 1):
        t = k * ts
        for due in emu.due(t):
            delivered += 1
            by_name[due.dst].receive(due.msg)
        for n, a in zip(names, agents):
            emu.send(n, t, a.step(k))
        sent += len(agents)
        if rec and k % every_rec == 0:
            rec.snap(t)
        # every period: the envelope of the state (a check only every interval would alias with
        # the delay: the reference's mismatch mass can circulate as a pulse of period tau)
        x = np.array([a.p for a in agents] + [a.lam_v for a in agents])
        if lo is None:
            lo, hi = x.copy(), x.copy()
        else:
            np.minimum(lo, x, out=lo)
            np.maximum(hi, x, out=hi)
        if k % every_chk == 0:
            lam = x[len(agents) :]
            if not np.all(np.isfinite(x)) or np.any(np.abs(lam - mid) > far):
                diverged = True
                break
            envelopes.append((lo, hi))
            lo = hi = None
            if len(envelopes) > window:
                envelopes.pop(0)
                width = np.max(np.max([h for _, h in envelopes], axis=0) - np.min([m for m, _ in envelopes], axis=0))
                if t >= t_min + STATIONARY_S and width < tol:
                    converged, t_conv = True, t - STATIONARY_S
                    break
    if rec:
        rec.snap(k * ts)
    p = np.array([a.p for a in agents])
    lam = np.array([a.lam_v for a in agents])
    return Outcome(
        algorithm,
        _delay_of(delay_s),
        p,
        lam,
        k,
        delivered,
        sent,
        converged,
        diverged,
        t_conv,
        rec.series() if rec else None,
        time.perf_counter() - t_wall,
    )


def _delay_of(d: float | Links) -> float:
    return float(d.default.delay_s) if isinstance(d, Links) else float(d)


def _max_delay(d: float | Links) -> float:
    if isinstance(d, Links):
        return max([d.default.delay_s, *(p.delay_s + p.jitter_s for p in d.edges.values())])
    return float(d)


class _Recorder:
    def __init__(self, agents):
        self.agents = agents
        self.t: list[float] = []
        self.rows: list[tuple] = []

    def snap(self, t: float) -> None:
        row = tuple(a.p for a in self.agents) + tuple(a.lam_v for a in self.agents)
        if self.rows and row == self.rows[-1]:
            return
        self.t.append(t)
        self.rows.append(row)

    def series(self) -> Series:
        n = len(self.agents)
        x = np.array(self.rows, float).reshape(-1, 2 * n)
        return Series(np.array(self.t), x[:, :n], x[:, n:])


# ----------------------------------------------------------------------------------------------


def must_balance(s: DispatchSettings, algorithm: str) -> bool:
    """Whether ``algorithm`` keeps sum P = P_L by construction, so that a run of it that ends off
    balance (or does not converge) is a failure of the tool: "T. icost" with limits "carry" (sum
    (P* + carry) is invariant) and "T. ref." (sum y + sum P is invariant). The non-triggered
    variants mix delayed and current values and drift (Table 5.3's icost rows; ref. diverges beyond
    a few periods of delay), and "clip" loses what crosses a limit: for them an imbalance is a
    finding about the algorithm, reported in the status, not a failure."""
    return algorithm == "triggered_ref" or (algorithm == "triggered_icost" and s.params.limits == "carry")


def run_status(o: Outcome, e_bal_mw: float, tol_mw: float) -> str:
    """One of :data:`STATUSES`: diverged, not converged, or (converged) balanced when |e_bal| <=
    ``tol_mw``."""
    if o.diverged:
        return "diverged"
    if not o.converged:
        return "not converged"
    return "balanced" if abs(e_bal_mw) <= tol_mw else "unbalanced"


def _outcome_dict(s: DispatchSettings, o: Outcome, demand: float) -> dict:
    c = s.costs
    total = float(o.p.sum())
    own = centralised(c, total)
    e_bal = total - demand
    status = run_status(o, e_bal, balance_tolerance(c.n, s.params.eps_p))
    return {
        "algorithm": o.algorithm,
        "delay_s": o.delay_s,
        "cost_per_h": c.total_cost(o.p),
        "p_gen_mw": total,
        "p_mw": dict(zip(s.names, map(float, o.p))),
        "lambda": dict(zip(s.names, map(float, o.lam))),
        "iterations": int(o.iterations),
        "messages": int(o.messages),
        "broadcasts": int(o.broadcasts),
        "converged": bool(o.converged),
        "diverged": bool(o.diverged),
        "e_bal_mw": e_bal,
        "status": status,
        "must_balance": must_balance(s, o.algorithm),
        "wall_time_to_converge_s": o.t_converged,
        "optimal_cost_at_p_gen_per_h": own.cost_per_h if own.feasible else None,
        "compute_s": o.compute_s,
    }


def run_settings(
    s: DispatchSettings,
    delays: Iterable[float] | None = None,
    plot_dir=None,
    algorithms: Iterable[str] = ALGORITHMS,
    seed: int = 0,
    name: str = "dispatch",
    series: bool = False,
    start_rule: str | None = None,
) -> dict:
    """:func:`run` on parsed settings (tests and other drivers); ``start_rule`` names where the start
    came from (a key of :data:`START_RULES`; default: the p0_mw column if any, else the balanced
    share of demand_mw)."""
    delays = list(s.delays_s if delays is None else delays)
    algorithms = list(algorithms)
    for alg in algorithms:
        if alg not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {alg!r} (known: {', '.join(ALGORITHMS)})")
    for d in delays:
        if not d >= 0:
            raise ValueError(f"link delays must be >= 0 s, got {d!r}")
    p0 = s.initial_mw()
    demand = float(p0.sum()) if s.demand_mw is None else float(s.demand_mw)
    cen = centralised(s.costs, demand)
    b = gamma_bounds(s.costs, s.graph.adjacency())
    out = {
        "scenario": name,
        "demand_mw": demand,
        "start": {
            "rule": start_rule or ("p0_mw" if s.p0_mw is not None else "balanced_share"),
            "p_mw": dict(zip(s.names, map(float, p0))),
        },
        "balance_tolerance_mw": balance_tolerance(s.costs.n, s.params.eps_p),
        "gamma": s.gamma,
        "gamma_auto": s.gamma_auto,
        "epsilon": s.epsilon,
        "gamma_c": s.gamma_c,
        "sample_s": s.sample_s,
        "buffer": s.buffer,
        "delays_s": delays,
        "gamma_bounds": b._asdict(),
        "centralised": {
            "lambda": cen.lam,
            "p_mw": dict(zip(s.names, map(float, cen.p_mw))),
            "cost_per_h": cen.cost_per_h,
            "feasible": cen.feasible,
        },
        "runs": [],
    }
    keep = {}
    with Progress(f"dispatch {name}", len(delays) * len(algorithms), "runs") as bar:
        for d in delays:
            for alg in algorithms:
                bar.doing(f"{LABELS[alg]} at {d * 1e3:g} ms")
                run = run_triggered if alg.startswith("triggered") else run_periodic
                o = run(s, alg, d, p0, seed=seed, record=plot_dir is not None or series)
                r = _outcome_dict(s, o, demand)
                if series and o.series is not None:
                    r["series"] = {
                        "t": o.series.t.tolist(),
                        "p_mw": o.series.p.tolist(),
                        "lambda": o.series.lam.tolist(),
                    }
                out["runs"].append(r)
                keep[(d, alg)] = o
                bar.advance()
    out["failed"] = [f"{r['algorithm']} at {r['delay_s']:g} s" for r in out["runs"] if _failed(r)]
    out["status"] = "failed" if out["failed"] else "ok"
    if plot_dir is not None:
        out["plots"] = plot(s, keep, cen, Path(plot_dir), name)
    return out


def _failed(r: dict) -> bool:
    return r["must_balance"] and r["status"] != "balanced"


def exit_code(result: dict) -> int:
    """The exit status of ``gridswarm dispatch`` for a :func:`run` result: 0 when every run that
    must balance (:func:`must_balance`) ended balanced, 1 otherwise (2, bad input, is raised
    before any run)."""
    return 1 if result["failed"] else 0


def start_of(sc: Scenario) -> tuple[DispatchSettings, str]:
    """The dispatch settings of ``sc`` with the operating point the offline runs start from, and the
    rule that gave it (a key of :data:`START_RULES`): the p0_mw column; else the balanced share of
    demand_mw; else, for a case with a network, the converters' P in its power flow [MW] (the
    plant's initial point, from which the first dispatch of a plant run at start_s = 0 starts).
    A power-flow total the units cannot serve is an InputError."""
    d = sc.dispatch
    if d.p0_mw is not None:
        return d, "p0_mw"
    if d.demand_mw is not None:
        return d, "balanced_share"
    from gridswarm.plant import powerflow

    system = sc.needs_system()
    pf = powerflow.solve(system)
    if not pf.converged:
        raise InputError(
            f"{sc.name}: [dispatch] has no demand_mw or p0_mw column and the power flow, which would give "
            f"the start, did not converge (largest mismatch {pf.mismatch:.3g} pu)"
        )
    names = list(system.gfr.names)
    p = np.array([pf.gfr_p[names.index(n)] for n in d.names]) * system.bases.s_va / 1e6
    lo, hi = float(d.costs.p_min.sum()), float(d.costs.p_max.sum())
    if not lo - 1e-9 <= p.sum() <= hi + 1e-9:
        raise InputError(
            f"{sc.name}: [dispatch] has no demand_mw, and the power flow's {p.sum():g} MW is outside what the "
            f"units can give together ({lo:g} to {hi:g} MW): give demand_mw or a p0_mw column"
        )
    return dataclasses.replace(d, p0_mw=p), "power_flow"


def run(scenario_path_or_name, delays: list[float] | None = None, plot_dir=None) -> dict:
    """The benchmark of Section 5.3.1 for a scenario with a [dispatch] section: the centralised
    optimum and every algorithm for each link delay (``delays`` [s], default the scenario's
    ``delay_s``), from the start of :func:`start_of`, with PNG plots into ``plot_dir`` if given.
    Returns the JSON contract

        {"demand_mw", "start": {"rule", "p_mw"}, "balance_tolerance_mw", "status" ("ok" | "failed"),
         "failed": ["<algorithm> at <delay> s", ...],
         "centralised": {"lambda", "p_mw": {name: MW}, "cost_per_h", "feasible"},
         "runs": [{"algorithm", "delay_s", "cost_per_h", "p_gen_mw", "p_mw", "lambda", "iterations",
                   "messages", "converged", "e_bal_mw", "status", "must_balance",
                   "wall_time_to_converge_s", ...}], ...}
    """
    sc = load_scenario(scenario_path_or_name)
    if sc.dispatch is None:
        raise sc.source.err("this needs a [dispatch] section", "")
    s, rule = start_of(sc)
    return run_settings(s, delays, plot_dir, name=sc.name, start_rule=rule)


# ----------------------------------------------------------------------------------------------


def format_table(result: dict) -> str:
    """Table 5.3 side by side: one block per delay case, the centralised row first."""
    cen = result["centralised"]
    head = (
        f"{'case':>8}  {'algorithm':<16} {'cost [$/h]':>12} {'P_gen [MW]':>11} {'e_bal [MW]':>11} "
        f"{'iter.':>6} {'messages':>9} {'t_conv [s]':>10}  status"
    )
    lines = [
        f"dispatch {result.get('scenario', '')}: demand {result['demand_mw']:.4f} MW "
        f"(start: {START_RULES[result['start']['rule']]}), gamma = {result['gamma']:.4g}, epsilon = "
        f"{result['epsilon']:.4g}; centralised lambda* = {cen['lambda']:.6f} $/MWh",
        head,
        "-" * len(head),
    ]
    delays = sorted({r["delay_s"] for r in result["runs"]})
    for d in delays:
        case = f"{d * 1e3:g} ms"
        lines.append(
            f"{case:>8}  {LABELS['centralised']:<16} {cen['cost_per_h']:>12.4f} "
            f"{sum(cen['p_mw'].values()):>11.4f} {'':>11} {'':>6} {'':>9} {'':>10}  "
            + ("optimal" if cen["feasible"] else "infeasible")
        )
        for r in result["runs"]:
            if r["delay_s"] != d:
                continue
            status = r["status"] + ("" if r["must_balance"] else " *") + (" FAILED" if _failed(r) else "")
            tc = r["wall_time_to_converge_s"]
            lines.append(
                f"{'':>8}  {LABELS[r['algorithm']]:<16} {r['cost_per_h']:>12.4f} {r['p_gen_mw']:>11.4f} "
                f"{r['e_bal_mw']:>+11.4f} {r['iterations']:>6d} {r['messages']:>9d} "
                f"{'-' if tc is None else f'{tc:.2f}':>10}  {status}"
            )
    lines.append(
        "iter.: iterations (non-triggered: update periods); messages: link deliveries; t_conv: simulated "
        "time to converge"
    )
    tol = result["balance_tolerance_mw"]
    lines.append(
        f"balanced: converged with |e_bal| <= {tol:.3g} MW (n x tolerance); *: the algorithm does not keep the "
        "demand by construction (non-triggered, or limits = clip): its status is a finding, not a failure"
    )
    if result["failed"]:
        lines.append(f"FAILED: {', '.join(result['failed'])} should have balanced and did not")
    return "\n".join(lines)


def plot(s: DispatchSettings, runs: dict, cen, plot_dir: Path, name: str) -> list[str]:  # noqa: C901
    """Per delay case: totals (cost and sum P*, Figures 5.4-5.6, the reference algorithm on its own
    axes) and per-agent lambda_v,i and P*_i for every algorithm (Figure 5.7). Returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plot_dir.mkdir(parents=True, exist_ok=True)
    files = []
    c = s.costs
    for d in sorted({k[0] for k in runs}):
        mine = {alg: o for (dd, alg), o in runs.items() if dd == d and o.series is not None}
        if not mine:
            continue
        tag = f"{name}_{d * 1e3:g}ms"
        fig, ax = plt.subplots(2, 2, figsize=(11, 7), sharex="col", squeeze=False)
        for alg, o in mine.items():
            row = 1 if alg == "ref" else 0
            cost = (c.c_a * o.series.p + c.c_b) * o.series.p + c.c_c
            ax[row, 0].step(o.series.t, cost.sum(axis=1), where="post", label=LABELS[alg])
            ax[row, 1].step(o.series.t, o.series.p.sum(axis=1), where="post", label=LABELS[alg])
        for row in (0, 1):
            ax[row, 0].axhline(cen.cost_per_h, color="k", ls="--", lw=0.8, label="Centr.")
            ax[row, 1].axhline(float(cen.p_mw.sum()), color="k", ls="--", lw=0.8, label="Centr.")
            ax[row, 0].set_ylabel("total cost [$/h]")
            ax[row, 1].set_ylabel("sum P* [MW]")
            for a in ax[row]:
                a.legend(fontsize=8)
                a.grid(alpha=0.3)
        for a in ax[1]:
            a.set_xlabel("time [s]")
        fig.suptitle(f"{name}: delay {d * 1e3:g} ms")
        fig.tight_layout()
        path = plot_dir / f"{tag}_totals.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(str(path))
        fig, ax = plt.subplots(len(mine), 2, figsize=(11, 2.6 * len(mine)), squeeze=False)
        for row, (alg, o) in enumerate(mine.items()):
            for i, n in enumerate(s.names):
                ax[row, 0].step(o.series.t, o.series.lam[:, i], where="post", label=n)
                ax[row, 1].step(o.series.t, o.series.p[:, i], where="post", label=n)
            ax[row, 0].set_ylabel(f"{LABELS[alg]}\nlambda_v [$/MWh]")
            ax[row, 1].set_ylabel("P* [MW]")
            if alg == "ref" and o.diverged:
                ax[row, 0].set_title("diverged", fontsize=9)
            for a in ax[row]:
                a.grid(alpha=0.3)
            if s.costs.n <= 10:
                ax[row, 1].legend(fontsize=7, ncol=2)
        for a in ax[-1]:
            a.set_xlabel("time [s]")
        fig.tight_layout()
        path = plot_dir / f"{tag}_agents.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(str(path))
    return files


# ----------------------------------------------------------------------------------------------


def random_instance(
    n: int,
    seed: int,
    extra_degree: float = 3.0,
    load: float | None = None,
    gamma: float | None = None,
    params: EdParams | None = None,
    uneven: bool = False,
    graph: str = "random",
    span_mw: tuple[float, float] = (10.0, 80.0),
) -> DispatchSettings:
    """A random dispatch problem (seeded): n units with c_b ~ U[2, 4] $/MWh, c_a ~ U[0.02, 0.04]
    $/MW^2h (the ranges of Section 5.3.2), P_min ~ U[0, span_max / 8] and P_max = P_min +
    U[``span_mw``] (default: P_min ~ U[0, 10] MW, P_max - P_min ~ U[10, 80] MW; a narrow span such
    as the 0.8 MW of the 69-bus case makes the marginal costs flat over the range, so that most
    units end at a limit); the operating point has every unit at the fraction ``load`` of its range
    (default U[0.15, 0.85]), or with ``uneven`` a random split of the same total; a connected
    symmetric ``graph``: "random" (a ring plus random chords, about ``extra_degree`` more links per
    agent), "ring" or "path" (G1 - G2 - ... - Gn, both directions); gamma default as "auto"."""
    if graph not in ("random", "ring", "path"):
        raise ValueError(f"graph must be 'random', 'ring' or 'path', got {graph!r}")
    rng = np.random.default_rng(seed)
    names = tuple(f"G{i + 1}" for i in range(n))
    c_b, c_a = rng.uniform(2, 4, n), rng.uniform(0.02, 0.04, n)
    p_min = rng.uniform(0, 10, n) * (span_mw[1] / 80.0)
    p_max = p_min + rng.uniform(span_mw[0], span_mw[1], n)
    costs = Costs(names, c_a, c_b, np.zeros(n), p_min, p_max)
    f = rng.uniform(0.15, 0.85) if load is None else load
    if uneven:  # a random operating point with the same total (a harder start)
        w = rng.dirichlet(np.ones(n))
        p0 = p_min + w * f * (p_max - p_min).sum()
        for _ in range(50):  # push what is above P_max onto the others, keeping the total
            over = np.maximum(p0 - p_max, 0.0)
            if over.sum() < 1e-9:
                break
            p0 = np.minimum(p0, p_max)
            room = p_max - p0
            p0 += over.sum() * room / room.sum()
    else:  # every unit at the same fraction of its range, as equal per-unit droops share
        p0 = p_min + f * (p_max - p_min)
    if graph == "path" or n == 2:
        edges = {e for i in range(n - 1) for e in ((names[i], names[i + 1], 1.0), (names[i + 1], names[i], 1.0))}
    else:
        edges = set(ring(names))
    if graph == "random":
        for _ in range(int(round(extra_degree * n / 2))):
            i, j = rng.choice(n, 2, replace=False)
            edges |= {(names[i], names[j], 1.0), (names[j], names[i], 1.0)}
    comm = CommGraph(names, tuple(sorted(edges)))
    A = comm.adjacency()
    return DispatchSettings(
        costs=costs,
        graph=comm,
        gamma=auto_gamma(costs, A) if gamma is None else gamma,
        epsilon=0.008,
        params=params or EdParams(),
        p0_mw=p0,
        demand_mw=float(p0.sum()),
        names=names,
        secondary="none",
    )


def bench(
    n: int = 100,
    seed: int = 1,
    delays: Iterable[float] = (0.05, 0.1, 0.2),
    gamma: float | None = None,
) -> dict:
    """The offline consensus (triggered proposed ED) on ``n`` agents with random costs and limits on a
    random connected symmetric graph (:func:`random_instance`): per delay case, the iterations,
    messages, simulated time to converge and the real time the run took (the target is under 1 s
    for 100 agents). ``gamma`` default: 2 / (x_2 + x_max) with x the eigenvalues of 2 C_A L, the
    best step of the unsaturated iteration (on such graphs the bound (5.27) is far below it)."""
    s0 = random_instance(n, seed)
    x = iteration_eigs(s0.costs, s0.graph.adjacency())
    g = 2.0 / (x[1] + x[-1]) if gamma is None else gamma
    s = random_instance(n, seed, gamma=g)
    p0 = s.initial_mw()
    demand = float(p0.sum())
    cen = centralised(s.costs, demand)
    out = {
        "agents": n,
        "links": len(s.graph.edges),
        "seed": seed,
        "gamma": g,
        "demand_mw": demand,
        "centralised_cost_per_h": cen.cost_per_h,
        "cases": [],
    }
    for d in delays:
        o = run_triggered(s, "triggered_icost", d, p0, record=False)
        own = centralised(s.costs, float(o.p.sum()))
        case = {
            "delay_s": float(d),
            "iterations": o.iterations,
            "messages": o.messages,
            "wall_time_to_converge_s": o.t_converged,
            "compute_s": o.compute_s,
            "converged": o.converged,
            "e_bal_mw": float(o.p.sum()) - demand,
            "cost_gap_rel": (s.costs.total_cost(o.p) - own.cost_per_h) / own.cost_per_h,
            "saturated": int(np.sum((o.p <= s.costs.p_min) | (o.p >= s.costs.p_max))),
        }
        out["cases"].append(case)
    return out


def format_bench(result: dict) -> str:
    """One line per delay case of :func:`bench`."""
    lines = []
    for c in result["cases"]:
        t = c["wall_time_to_converge_s"]
        lines.append(
            f"{result['agents']} agents, {result['links']} links, delay {c['delay_s'] * 1e3:g} ms: "
            f"{c['iterations']} iterations, {c['messages']} messages, converged in "
            f"{t if t is not None else math.nan:.2f} s simulated, {c['compute_s']:.3f} s real; "
            f"e_bal {c['e_bal_mw']:+.2e} MW, cost gap {c['cost_gap_rel']:.1e}"
        )
    return "\n".join(lines)
