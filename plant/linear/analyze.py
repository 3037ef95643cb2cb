"""``gridswarm analyze``: the small-signal report of a scenario (spec 03, spec A 3, spec 02b 4.3).

The scenario's plant is linearised exactly at its power-flow operating point in the frame of its
first converter (Chapter 3: DG1 is the angle reference, so the rotation symmetry of a fixed frame
leaves no zero eigenvalue), closed with every agent's consensus secondary law and a Pade block per
delayed (link, signal) pair (``closed_loop``). Inputs: the secondary references omega_ref and v_ref
(Chapter 3's leader set points) and current injections (d, q) at every AC bus that can take one
(a bus joined only by inductors cannot: a current step there is an impulse in its voltage; add a
tiny shunt to have them); outputs: frequency, |v_o|, P and Q of every converter (spec 02b 4.3,
spec 03 5.4).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from bridge.config import run_config
from scipy.linalg import null_space

from plant.linear.closed_loop import LinearModel, closed_loop, critical_delay, delay_sweep, structural
from plant.linear.modal import ModalResult, modes, participation, phase_magnitude
from plant.linear.relevance import relevance_on_subspace
from plant.model import Model
from plant.scenario import load_scenario, resolve_scenario

GROUPS = {"theta": "frame", "Pf": "LPFP", "Qf": "LPFQ", "PIvd": "VC", "PIvq": "VC", "PIid": "CC", "PIiq": "CC",
          "ild": "Lf", "ilq": "Lf", "vod": "Cf", "voq": "Cf", "iod": "Lc", "ioq": "Lc", "VIzd": "VI", "VIzq": "VI",
          "w*": "omega*", "E*": "E*"}


def element_of(name: str, kinds: dict[str, str]) -> str:
    """Element type of a state (the groups of Table 3.7): a converter's internal group, Lines, Loads,
    Buses or Delays."""
    if name.startswith("Delay-"):
        return "Delays"
    device, _, state = name.rpartition("/")
    if state in GROUPS and kinds.get(device) in ("gfr", "coupling"):
        return GROUPS[state]
    return {"line": "Lines", "load": "Loads"}.get(kinds.get(device), "Buses" if device.startswith("bus")
                                                  else kinds.get(device, "other"))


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


def linear_model(scenario: str, order: int = 3):
    """(build, model): build(T) is the closed-loop LinearModel with link delay T [s] (None: the
    scenario's links), from one exact linearisation of the plant."""
    sc = load_scenario(resolve_scenario(scenario))
    cfg = run_config(sc)
    model = Model(dataclasses.replace(sc.system, frame="device"))
    x0 = model.initial_state()
    A, B, C, D, u_names, y_names = model.linearize(0.0, x0, inputs=("injection",), outputs=("freq", "v", "P", "Q"))
    g = sc.system.gfr

    def build(delay_s: float | None = None) -> LinearModel:
        return closed_loop(A, C, model.state_names(), y_names, cfg, g.m_p, g.n_q, delay_s=delay_s, order=order,
                           B=B, D=D, input_names=u_names, references=True)

    return build, model


def validate_reduction(scenario: str, levels: dict, duration: float | None = None) -> dict:
    """Simulate the scenario with the full model (its own solver) and with the levels chosen, from
    the same power flow, over its events; errors of frequency and P of every converter on a 1 ms
    grid (absolute [pu] and relative to the full model's excursion) and both real-time factors."""
    from plant.levels import with_levels
    from plant.simulate import simulate

    sc = load_scenario(resolve_scenario(scenario))
    duration = duration if duration is not None else min(sc.run.duration, 3.0)
    events = [e for e in sc.events if e.t < duration]
    full = simulate(Model(sc.system), duration, sc.run.step, "auto", events, record_every=int(round(1e-3 / sc.run.step)))
    red_model = Model(with_levels(sc.system, **levels))
    h = 1e-3 if red_model.n < 100 else sc.run.step
    red = simulate(red_model, duration, h, "auto", events, record_every=int(round(1e-3 / h)))
    n = min(full.t.size, red.t.size)
    exc = float(np.max(np.abs(full.outputs["freq"][:n] - full.outputs["freq"][0])))
    ew = float(np.max(np.abs(full.outputs["freq"][:n] - red.outputs["freq"][:n])))
    ep = float(np.max(np.abs(full.outputs["P"][:n] - red.outputs["P"][:n])))
    return dict(levels=levels, states_full=len(full.state_names), states_reduced=len(red.state_names),
                solver_full=full.meta["solver"], solver_reduced=red.meta["solver"], step_reduced_s=h,
                rtf_full=full.meta["rtf"], rtf_reduced=red.meta["rtf"], freq_error_pu=ew,
                freq_error_rel=ew / exc if exc > 0 else None, p_error_pu=ep, duration_s=duration)


def report(scenario: str, eig: bool = True, participation: bool = True, rel: bool = True,
           delays: np.ndarray | None = None, plots: Path | None = None, n_dominant: int = 3,
           reduce: float | None = None) -> dict:
    """The JSON contract: {"eigenvalues": [{"re", "im", "freq_hz", "damping", "dominant_states"}],
    "relevance": [{"state", "element", "rc_max", "rc_sum"}], "critical_delay_s": null or a number},
    plus "states", "relevance_by_element", with a sweep "delay_sweep" (max real part per delay) and
    with ``reduce`` a relevance threshold: "reduction" (the levels chosen, validated by simulation)."""
    build, model = linear_model(scenario)
    lin = build()
    kinds = {name: kind for name, kind in zip(model.br.name, model.br.kind)}
    kinds.update({n: b.kind for b in model.blocks for n in b.names})
    N = kcl_basis(model, lin.A.shape[0])
    # The contract's keys are always there: empty lists for what was not asked.
    out: dict = {"scenario": scenario, "states": lin.A.shape[0], "kcl_invariants": lin.A.shape[0] - N.shape[1],
                 "eigenvalues": [], "relevance": [], "critical_delay_s": None}
    md = restricted_modes(lin.A, N, lin.state_names)
    if eig or participation:
        order = np.argsort(md.damping)
        out["eigenvalues"] = [dict(re=float(md.lam[i].real), im=float(md.lam[i].imag),
                                   freq_hz=float(md.lam[i].imag / (2 * np.pi)), damping=float(md.damping[i]),
                                   dominant_states=[s for s, _ in md.dominant_states(i, n_dominant)]
                                   if participation else [])
                              for i in order if not structural(md.lam[i:i + 1])[0]]
    if rel:
        r = relevance_on_subspace(lin.A, lin.B, lin.C, N, lin.D, names=lin.state_names)
        out["relevance"] = sorted(
            (dict(state=s, element=element_of(s, kinds), rc_max=float(a), rc_sum=float(b))
             for s, a, b in zip(lin.state_names, r.rc_max, r.rc_sum)), key=lambda d: -d["rc_max"])
        groups = {}
        for d in out["relevance"]:
            groups[d["element"]] = max(groups.get(d["element"], 0.0), d["rc_max"])
        out["relevance_by_element"] = dict(sorted(groups.items(), key=lambda kv: -kv[1]))
    if reduce is not None:
        from plant.levels import levels_from_relevance

        if "relevance_by_element" not in out:
            raise ValueError("a reduction from the relevance report needs the relevance (--relevance)")
        out["reduction"] = dict(threshold=reduce, **validate_reduction(
            scenario, levels_from_relevance(out["relevance_by_element"], reduce)))
    if delays is not None:
        sweep = delay_sweep(build, delays)
        out["delay_sweep"] = [dict(delay_s=T, max_re=float(np.max(lam[~structural(lam)].real))) for T, lam in sweep]
        out["critical_delay_s"] = critical_delay(build, delays)
        if plots is not None:
            _plot_sweep(sweep, Path(plots))
    if plots is not None:
        _plot_modes(md.lam, out.get("relevance"), Path(plots))
    return out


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
