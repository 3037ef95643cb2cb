"""``gridswarm analyze``: the small-signal report of a scenario (thesis Chapter 3, Appendix A.3, Section 2.7.2).

The scenario's plant is linearised exactly at its power-flow operating point in the frame of its
first converter (Chapter 3: DG1 is the angle reference, so the rotation symmetry of a fixed frame
leaves no zero eigenvalue), closed with every agent's consensus secondary law and a Pade block per
delayed (link, signal) pair (``closed_loop``). Inputs: the secondary references omega_ref and v_ref
(Chapter 3's leader set points) and current injections (d, q) at every AC bus that can take one
(a bus joined only by inductors cannot: a current step there is an impulse in its voltage; add a
tiny shunt to have them), optionally load admittances; outputs: frequency, |v_o|, P and Q of every
converter (as in Section 3.5) and any other measurement asked. The relevance is computed
for a chosen subset of both (``io_selection``).
"""

from __future__ import annotations

import dataclasses
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from scipy.linalg import null_space

from gridswarm.app.closed_loop import LinearModel, closed_loop, critical_delay, delay_sweep, structural
from gridswarm.app.tables import table
from gridswarm.errors import InputError
from gridswarm.plant.linear.modal import ModalResult, modes, participation, phase_magnitude
from gridswarm.plant.linear.relevance import relevance_on_subspace
from gridswarm.plant.linear.statespace import linearize
from gridswarm.plant.model import Model
from gridswarm.scenario import Scenario, load_scenario

GROUPS = {
    "theta": "frame",
    "Pf": "LPFP",
    "Qf": "LPFQ",
    "PIvd": "VC",
    "PIvq": "VC",
    "PIid": "CC",
    "PIiq": "CC",
    "ild": "Lf",
    "ilq": "Lf",
    "vod": "Cf",
    "voq": "Cf",
    "iod": "Lc",
    "ioq": "Lc",
    "VIzd": "VI",
    "VIzq": "VI",
    "w*": "omega*",
    "E*": "E*",
}


def element_of(name: str, kinds: dict[str, str]) -> str:
    """Element type of a state (the groups of Table 3.7): a converter's internal group, Lines, Loads,
    Buses or Delays."""
    if name.startswith("Delay-"):
        return "Delays"
    device, _, state = name.rpartition("/")
    if state in GROUPS and kinds.get(device) in ("gfr", "coupling"):
        return GROUPS[state]
    return {"line": "Lines", "load": "Loads"}.get(
        kinds.get(device), "Buses" if device.startswith("bus") else kinds.get(device, "other")
    )


def kcl_basis(model: Model, n_total: int) -> np.ndarray:
    """Orthonormal basis of the states that satisfy KCL at every bus joined only by inductors.

    There the exact-KCL model differentiates KCL (plant/network.py), so the KCL residual is a
    constant of the motion: the linear model carries one zero eigenvalue per such constraint, which
    no input excites and no output sees. Analyses restrict the model to this basis (n_total counts
    the closed loop's extra Pade states, which KCL does not touch)."""
    alg, L = model.alg, model.layout
    pos = np.searchsorted(L.branch_states, alg.dyn)
    A2 = alg.Ad[alg.rows2].toarray()
    K = np.zeros((2 * A2.shape[0], n_total))
    K[0::2, L.branch_slice.start + 2 * pos] = A2
    K[1::2, L.branch_slice.start + 2 * pos + 1] = A2
    return null_space(K) if K.shape[0] else np.eye(n_total)


def restricted_modes(A: np.ndarray, N: np.ndarray, names: list[str]) -> ModalResult:
    """Modes of A on range(N) with eigenvectors in the original states (V = N V_r, W = W_r N^T)."""
    m = modes(N.T @ A @ N)
    V, W = N @ m.V, m.W @ N.T
    return ModalResult(m.lam, V, W, participation(V, W), list(names), m.cond)


LAW_OUTPUTS = ("freq", "v", "p_f", "q_f")  # what the consensus laws read; always linearised


def linear_model(scenario: str | Scenario, order: int = 3, inputs=("injection",), outputs=()):
    """(build, model): build(T) is the closed-loop LinearModel with link delay T [s] (None: the
    scenario's links), from one exact linearisation of the plant with the plant ``inputs`` of
    ``plant.linear.linearize`` (plus the references) and outputs LAW_OUTPUTS + ``outputs``."""
    sc = load_scenario(scenario)
    swarm = sc.needs_swarm()
    model = Model(dataclasses.replace(sc.system, frame="device"))
    x0 = model.initial_state()
    outs = LAW_OUTPUTS + tuple(o for o in outputs if o not in LAW_OUTPUTS)
    A, B, C, D, u_names, y_names = linearize(model, 0.0, x0, inputs=tuple(inputs), outputs=outs)
    g = sc.system.gfr

    def build(delay_s: float | None = None) -> LinearModel:
        return closed_loop(
            A,
            C,
            model.state_names(),
            y_names,
            swarm,
            g.m_p,
            g.n_q,
            delay_s=delay_s,
            order=order,
            B=B,
            D=D,
            input_names=u_names,
            references=True,
        )

    return build, model


def validate_reduction(scenario: str | Scenario, levels: dict, duration: float | None = None) -> dict:
    """``compare_levels`` on a scenario over its events (at most its first 3 s)."""
    sc = load_scenario(scenario)
    duration = duration if duration is not None else min(sc.run.duration, 3.0)
    return compare_levels(sc.system, levels, [e for e in sc.events if e.t < duration], duration, sc.run.step)


def compare_levels(system, levels: dict, events: list, duration: float, step: float) -> dict:
    """Simulate ``system`` with the full model (its own solver, step [s]) and with the ``levels`` of
    ``plant.levels.with_levels`` (the same step, or 1 ms where only ideal sources on a static network
    remain: the Kron-reduced RK4 solver), from the same power flow, over ``events``;
    errors of frequency and P of every converter on a 1 ms grid (absolute [pu] and relative to the
    full model's excursion) and both real-time factors. "*_error_slow_*" leave out the 50 ms after
    each event: the electromagnetic transient of a switching, which the algebraic levels do not model
    by design (App. B.2)."""
    from gridswarm.plant.levels import with_levels
    from gridswarm.plant.simulate import simulate
    from gridswarm.plant.solvers import reduced as reduced_solver

    full = simulate(Model(system), duration, step, "auto", events, record_every=int(round(1e-3 / step)))
    red_model = Model(with_levels(system, **levels))
    h = 1e-3 if reduced_solver.supports(red_model) is None else step
    red = simulate(red_model, duration, h, "auto", events, record_every=int(round(1e-3 / h)))
    n = min(full.t.size, red.t.size)
    t = full.t[:n]
    slow = np.ones(n, bool)
    for e in events:
        slow &= ~((t >= e.t) & (t < e.t + 0.05))
    exc = float(np.max(np.abs(full.outputs["freq"][:n] - full.outputs["freq"][0])))
    dw = np.abs(full.outputs["freq"][:n] - red.outputs["freq"][:n]).max(axis=1)
    dp = np.abs(full.outputs["p_f"][:n] - red.outputs["p_f"][:n]).max(axis=1)
    rel = lambda e: e / exc if exc > 0 else None
    return dict(
        levels=levels,
        states_full=len(full.state_names),
        states_reduced=len(red.state_names),
        solver_full=full.meta["solver"],
        solver_reduced=red.meta["solver"],
        step_reduced_s=h,
        rtf_full=full.meta["rtf"],
        rtf_reduced=red.meta["rtf"],
        freq_error_pu=float(dw.max()),
        freq_error_rel=rel(float(dw.max())),
        p_error_pu=float(dp.max()),
        freq_error_slow_pu=float(dw[slow].max()),
        freq_error_slow_rel=rel(float(dw[slow].max())),
        p_error_slow_pu=float(dp[slow].max()),
        duration_s=duration,
    )


INPUT_GROUPS = {
    "injection": lambda n: n.startswith("bus"),
    "load": lambda n: n.endswith("/scale"),
    "references": lambda n: n in ("omega_ref", "v_ref"),
}


def io_selection(lin: LinearModel, inputs, outputs) -> tuple[np.ndarray, np.ndarray, np.ndarray, list, list]:
    """(B, C, D, input names, output names) of ``lin`` restricted to the chosen inputs (groups of
    INPUT_GROUPS or input names) and outputs (measurement names such as "freq", selecting that
    measurement of every device, output names such as "DG3/p_f", or "coi": the mean frequency of the
    converters, the centre-of-inertia output of Chapter 3 case 2)."""
    cols = []
    for w in inputs:
        chosen = INPUT_GROUPS.get(w, w.__eq__)
        hit = [k for k, n in enumerate(lin.input_names) if chosen(n)]
        if not hit and w not in INPUT_GROUPS:
            raise InputError(f"input {w!r}: neither one of {sorted(INPUT_GROUPS)} nor one of {lin.input_names}")
        cols += [k for k in hit if k not in cols]
    if not cols:
        raise InputError(f"the inputs {list(inputs)} select none of {lin.input_names}")
    n_out = len(lin.output_names)
    rows, names = [], []
    for w in outputs:
        hit = [
            k
            for k, n in enumerate(lin.output_names)
            if (n.endswith("/freq") if w == "coi" else n == w or n.endswith("/" + w))
        ]
        if not hit:
            raise InputError(f"output {w!r} selects nothing: 'coi', a measurement or one of {lin.output_names}")
        if w == "coi":
            row = np.zeros(n_out)
            row[hit] = 1.0 / len(hit)
            rows.append(row)
            names.append("coi/freq")
            continue
        rows += [np.eye(n_out)[k] for k in hit]
        names += [lin.output_names[k] for k in hit]
    S = np.array(rows)
    return lin.B[:, cols], S @ lin.C, S @ lin.D[:, cols], [lin.input_names[k] for k in cols], names


def report(
    scenario: str | Scenario,
    eig: bool = True,
    participation: bool = True,
    rel: bool = True,
    delays: np.ndarray | None = None,
    plots: Path | None = None,
    n_dominant: int = 3,
    reduce: float | None = None,
    inputs=("injection", "references"),
    outputs=LAW_OUTPUTS,
) -> dict:
    """The JSON contract: {"eigenvalues": [{"re", "im", "freq_hz", "damping", "dominant_states"}],
    "relevance": [{"state", "element", "rc_max", "rc_sum"}], "critical_delay_s": null or a number,
    "notes": the numerical warnings of the analysis, one line each}, plus "states",
    "relevance_by_element", "relevance_by_converter" (GFr name -> element -> max RC),
    with a sweep "delay_sweep" (max real part per delay) and
    with ``reduce`` a relevance threshold: "reduction" (the levels chosen, validated by simulation).
    The relevance is that of the chosen ``inputs`` to the chosen ``outputs`` (see ``io_selection``),
    listed in "relevance_inputs" and "relevance_outputs"."""
    # Linearise with what the selection needs: a group, or a name from it ("L1/scale", "DG3/p").
    plant_inputs = [g for g in ("injection", "load") if any(w == g or INPUT_GROUPS[g](w) for w in inputs)]
    plant_outputs = [w.rpartition("/")[2] for w in outputs if w != "coi"]
    build, model = linear_model(scenario, inputs=plant_inputs or ["injection"], outputs=plant_outputs)
    lin = build()
    kinds = {name: kind for name, kind in zip(model.br.name, model.br.kind)}
    kinds.update({n: b.kind for b in model.blocks for n in b.names})
    N = kcl_basis(model, lin.A.shape[0])
    # The contract's keys are always there: empty lists for what was not asked.
    out: dict = {
        "scenario": scenario.name if isinstance(scenario, Scenario) else scenario,
        "states": lin.A.shape[0],
        "kcl_invariants": lin.A.shape[0] - N.shape[1],
        "eigenvalues": [],
        "relevance": [],
        "critical_delay_s": None,
        "notes": [],  # the numerical warnings of the analysis, one line each
    }
    with noted(out["notes"], "eigenvalues"):
        md = restricted_modes(lin.A, N, lin.state_names)
    if eig or participation:
        order = np.argsort(md.damping)
        out["eigenvalues"] = [
            dict(
                re=float(md.lam[i].real),
                im=float(md.lam[i].imag),
                freq_hz=float(md.lam[i].imag / (2 * np.pi)),
                damping=float(md.damping[i]),
                dominant_states=[s for s, _ in md.dominant_states(i, n_dominant)] if participation else [],
            )
            for i in order
            if not structural(md.lam[i : i + 1])[0]
        ]
    if rel:
        B, C, D, out["relevance_inputs"], out["relevance_outputs"] = io_selection(lin, inputs, outputs)
        with noted(out["notes"], "relevance"):
            r = relevance_on_subspace(lin.A, B, C, N, D, names=lin.state_names)
        out["relevance"] = sorted(
            (
                dict(state=s, element=element_of(s, kinds), rc_max=float(a), rc_sum=float(b))
                for s, a, b in zip(lin.state_names, r.rc_max, r.rc_sum)
            ),
            key=lambda d: -d["rc_max"],
        )
        groups: dict = {}
        per_gfr: dict = {name: {} for name in model.gfr.names} if model.gfr is not None else {}
        for d in out["relevance"]:  # max RC per element type, overall and per converter
            for acc in (groups, per_gfr.get(d["state"].partition("/")[0])):
                if acc is not None:
                    acc[d["element"]] = max(acc.get(d["element"], 0.0), d["rc_max"])
        out["relevance_by_element"] = dict(sorted(groups.items(), key=lambda kv: -kv[1]))
        out["relevance_by_converter"] = per_gfr
    if reduce is not None:
        from gridswarm.plant.levels import levels_from_relevance

        if "relevance_by_element" not in out:
            raise InputError("a reduction from the relevance report needs the relevance (--relevance)")
        with noted(out["notes"], "reduction"):
            out["reduction"] = dict(
                threshold=reduce,
                **validate_reduction(
                    scenario, levels_from_relevance(out["relevance_by_element"], reduce, out["relevance_by_converter"])
                ),
            )
    if delays is not None:
        with noted(out["notes"], "delay sweep"):
            sweep = delay_sweep(build, delays)
            out["delay_sweep"] = [
                dict(delay_s=T, max_re=float(np.max(lam[~structural(lam)].real, initial=-np.inf))) for T, lam in sweep
            ]
            out["critical_delay_s"] = critical_delay(build, delays, max_re=[r["max_re"] for r in out["delay_sweep"]])
        if plots is not None:
            _plot_sweep(sweep, Path(plots))
    if plots is not None:
        _plot_modes(md.lam, out.get("relevance"), Path(plots))
    return out


SWEEP_ROWS = 20  # delays shown of a longer sweep (evenly spread, and the two around the crossing)


def format_report(rep: dict) -> str:
    """:func:`report` for the terminal: a table per part asked."""
    lines = [f"{rep['scenario']}: {rep['states']} states (closed loop with the consensus secondary and Pade links)"]
    if rep["eigenvalues"]:
        shown = rep["eigenvalues"][:25]
        lines.append(f"least damped modes ({len(shown)} of {len(rep['eigenvalues'])}):")
        lines += table(
            ["Re [1/s]", "Im [rad/s]", "f [Hz]", "damping", "dominant states"],
            [
                [
                    f"{e['re']:.4f}",
                    f"{e['im']:+.4f}",
                    f"{e['freq_hz']:.3f}",
                    f"{e['damping']:.4f}",
                    ", ".join(e["dominant_states"]),
                ]
                for e in shown
            ],
        )
    if rep["relevance"]:
        shown = rep["relevance"][:20]
        lines.append(f"most relevant states ({len(shown)} of {len(rep['relevance'])}):")
        lines += table(
            ["RC max", "RC sum-norm", "state", "element"],
            [[f"{d['rc_max']:.5f}", f"{d['rc_sum']:.2e}", d["state"], d["element"]] for d in shown],
        )
    if rep.get("relevance_by_element"):
        lines.append("largest RC by element type:")
        lines += table(["element", "RC max"], [[k, f"{v:.3f}"] for k, v in rep["relevance_by_element"].items()])
    if rep.get("reduction"):
        lines += _reduction_lines(rep["reduction"])
    if rep.get("delay_sweep"):
        lines += _sweep_lines(rep["delay_sweep"], rep["critical_delay_s"])
    lines += [f"note: {n}" for n in rep["notes"]]
    return "\n".join(lines)


def _reduction_lines(r: dict) -> list[str]:
    levels = ", ".join(
        f"{k} {v}" if isinstance(v, str) else f"{k} " + ", ".join(f"{n} {lv}" for n, lv in v.items())
        for k, v in r["levels"].items()
    )
    pct = lambda x: "-" if x is None else f"{100 * x:.2f} %"
    return [
        f"reduction at RC < {r['threshold']:g}: {levels or 'none'}; {r['states_reduced']} of {r['states_full']} states",
        f"  checked by simulation over {r['duration_s']:g} s:",
        *table(
            ["error of the reduced model", "frequency [pu]", "of the excursion", "P [pu]"],
            [
                ["all along", f"{r['freq_error_pu']:.2e}", pct(r["freq_error_rel"]), f"{r['p_error_pu']:.2e}"],
                [
                    "from 50 ms after each event",
                    f"{r['freq_error_slow_pu']:.2e}",
                    pct(r["freq_error_slow_rel"]),
                    f"{r['p_error_slow_pu']:.2e}",
                ],
            ],
            indent="    ",
        ),
        f"  real-time factor {r['rtf_reduced']:.0f} ({r['solver_reduced']}) against {r['rtf_full']:.0f} "
        f"({r['solver_full']}) for the full model",
    ]


def _sweep_lines(sweep: list[dict], crit: float | None) -> list[str]:
    """The delay sweep: at most SWEEP_ROWS delays, always the last stable and the first unstable."""
    n = len(sweep)
    keep = set(np.linspace(0, n - 1, min(n, SWEEP_ROWS)).round().astype(int).tolist())
    first = next((k for k, r in enumerate(sweep) if r["max_re"] > 0), None)
    if first is not None:
        keep |= {max(first - 1, 0), first}
    rows = [
        [
            f"{sweep[k]['delay_s'] * 1e3:g}",
            f"{sweep[k]['max_re']:+.4f}",
            "stable" if sweep[k]["max_re"] <= 0 else "UNSTABLE",
        ]
        for k in sorted(keep)
    ]
    shown = "" if len(keep) == n else f" ({len(keep)} of {n} delays; --json for all)"
    return [
        f"delay sweep{shown}: critical delay " + ("none in the sweep" if crit is None else f"{crit * 1e3:.1f} ms"),
        *table(["delay [ms]", "max Re [1/s]", "stability"], rows),
    ]


@contextmanager
def noted(notes: list[str], what: str):
    """The warnings raised inside (a solver's residual, values floored) as lines "<what>: <text>"
    appended to ``notes``, once each, instead of Python's display with the source line."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield
    for w in caught:
        line = f"{what}: {w.message}"
        if line not in notes:
            notes.append(line)


def _plot_modes(lam, rel, folder: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    ph, mag, stable = phase_magnitude(lam)
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.5))
    ax[0].semilogy(ph, mag, "o", ms=3)
    ax[0].axvline(90, color="r", lw=0.8)
    ax[0].set(xlabel="phase [deg]", ylabel="|lambda| [rad/s]", title="eigenvalues (thesis convention)")
    ax[1].plot(lam.real, lam.imag, "x", ms=4)
    ax[1].axvline(0, color="r", lw=0.8)
    ax[1].set_xscale("symlog", linthresh=1.0)
    ax[1].set(xlabel="Re [1/s]", ylabel="Im [rad/s]", title="complex plane")
    fig.tight_layout()
    fig.savefig(folder / "eigenvalues.png", dpi=110)
    plt.close(fig)
    if rel:
        top = rel[:30]
        fig, ax = plt.subplots(figsize=(8, 8))
        ax.barh([d["state"] for d in top][::-1], [d["rc_max"] for d in top][::-1])
        ax.set(xlabel="relevance coefficient (max-normalised)", title="most relevant states")
        fig.tight_layout()
        fig.savefig(folder / "relevance.png", dpi=110)
        plt.close(fig)


def _plot_sweep(sweep, folder: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 5))
    for T, lam in sweep:
        ph, mag, _ = phase_magnitude(lam[~structural(lam)])
        sc = ax.scatter(ph, mag, s=6, c=np.full(ph.size, T), vmin=sweep[0][0], vmax=sweep[-1][0], cmap="viridis")
    ax.set_yscale("log")
    ax.axvline(90, color="r", lw=0.8)
    ax.set(xlabel="phase [deg]", ylabel="|lambda| [rad/s]", title="root locus over the link delay")
    fig.colorbar(sc, label="delay [s]")
    fig.tight_layout()
    fig.savefig(folder / "delay_sweep.png", dpi=110)
    plt.close(fig)
