"""Plant performance bench: speed and accuracy of the plant solvers against a fixed baseline.

``run(quick=False, repeats=3) -> dict`` measures every case of ``CASES`` in one process;
``format_table(result) -> str`` prints it. Command line::

    python -c "import json, gridswarm.app.bench as b; r = b.run(); print(b.format_table(r))"

Contract (what every number means)
----------------------------------
Cases (all from the shipped scenarios, exact-KCL ``plant.model.Model``):

* ``ieee69-full``: the 69-bus microgrid as shipped (337 states), EMT solver, h = 100 us.
* ``ieee69-algebraic``: lines and loads static (``with_levels(lines="static", loads="static")``),
  full converters, EMT solver, h = 100 us.
* ``ieee69-reduced``: ``plant.levels.reduced(system)`` (algebraic network, ideal-source
  converters with power filters), reduced solver (numba RK4), h = 1 ms.
* ``ch3-case1``: the chapter-3 two-converter microgrid (frame forced to "fixed"), EMT, h = 100 us.

Scenario: the case's own scenario file, its events and duration (capped at 2 s): for ieee69 2 s
with the +20 % load step at bus 61 at t = 0.5 s; for ch3_case1 1 s with the +20 % step of L2 at
0.3 s.

* ``rtf``: simulated seconds / wall seconds of the solver's ``advance`` calls plus its
  ``apply_event`` call(s), recording the state on the 1 ms output grid as ``simulate`` does;
  model construction, solver set-up and measurement evaluation are outside the timer. Best of
  ``repeats`` runs, after one untimed warm-up run (numba compile/cache load excluded; the
  warm-up run also provides the trajectory for the errors). ``wall_per_sim_s`` = 1 / rtf.
* ``freq_error_pu`` / ``p_error_pu``: max over converters and over the 1 ms output grid of
  |omega - omega_ref| and |p - p_ref|, omega and p (instantaneous power at the capacitor node)
  from ``Model.measurements``. ``freq_excursion_pu`` = max |omega_ref - 1|; ``freq_error_rel`` =
  freq_error_pu / freq_excursion_pu.
* Reference (``reference`` field): ``scipy.integrate.solve_ivp(method="Radau", rtol=1e-9,
  atol=1e-11)`` on ``Model.rhs`` of the same model, one integration per event-free segment,
  evaluated on the 1 ms grid with ``t_eval`` (dense output), given the model's exact Jacobian. For ``ieee69-full`` and
  ``ieee69-algebraic`` Radau over the whole run takes well over 60 s here, so their reference is
  the EMT solver at h = 5 us; ``reference_check`` then holds a Radau run (same settings) on a
  window around the event, started from the EMT 5 us state, and its max difference to the EMT
  reference (1e-11 pu in omega). With ``quick=True``: the case's own solver at h/10.
* Baseline (``baseline_rtf``): ``solve_ivp(model.rhs, method="BDF", rtol=1e-6, atol=1e-8)`` on the
  exact-KCL ODE ``Model.rhs`` (bus voltages solved inside by index reduction), with a dense
  finite-difference Jacobian (``jacobian_for(model, "fd")``: central differences of the same rhs),
  ``t_eval`` = the 1 ms grid: our baseline for the plant speed targets.
  ``baseline_exact_jac_rtf`` / ``baseline_exact_jac_chunked_rtf``: the same two drives with the
  model's exact Jacobian (``Model.jacobian``, ~10x cheaper than the FD one), a stronger baseline.
  Driven once for the whole run: one integration from 0 to the event time, the event applied
  with ``Model.apply_event``, a second integration to the end; both segments timed. Best of
  ``repeats``. ``baseline_freq_error_pu`` / ``baseline_p_error_pu``: that run against the reference.
  Why not scipy's built-in FD Jacobian: it takes increments ~sqrt(eps) * max(atol, |y|), ~1e-16 on
  the ~15 near-zero states of the 69-bus model, below the rhs round-off (~1e-11); the Jacobian is
  then garbage, Newton fails and BDF re-evaluates it every step or two (113 Jacobians and 1.8e-5 s
  steps in 0.05 s of *steady state*). That would make the baseline a straw man, so the baseline
  gets an accurate dense FD Jacobian; the built-in one is still measured on 0 .. 0.05 s of steady
  state (0.01 s with ``quick``): ``baseline_scipy_fd_rtf`` and its stats.
  A one-shot baseline slower than 30 s is timed once, not best of ``repeats``.
* ``baseline_chunked_rtf``: the same solve_ivp restarted every 10 ms (a new ``solve_ivp`` call
  per exchange interval, as a co-simulation with set-point exchanges drives it: every restart
  rebuilds the dense FD Jacobian). Timed on a representative window, 0.1 s before the first event to
  0.2 s after it (0.05 s / 0.05 s with ``quick``), started from the reference state at the window
  start (same BDF settings and Jacobian), event applied at its chunk boundary;
  ``baseline_chunked_rtf`` = window length / wall of
  the window's ``solve_ivp`` calls (the wall per simulated second is taken as representative of
  the whole run; the window holds the event and its transient, the costliest part, so this is,
  if anything, a low estimate of the whole-run chunked rtf). Best of ``repeats``
  (``baseline_chunked_window_s`` gives the window).
* Reduced case only: ``model_freq_error_pu`` / ``model_p_error_pu``: the reduced solver's output
  against the reference of the FULL-order case (``ieee69-full``), i.e. its model error;
  ``model_freq_error_rel`` = model_freq_error_pu / the full-order excursion.

Appendix A (Table A.5, the published VFlexP times): ``appendix_a`` holds the 50-s runs of Figs. A.4, A.6 and A.8
(scenarios ``appA_case{1,2,3}_exact``: exact KCL, the load pulse at 25-26.2 s) with the variable-step
BDF solver ("adaptive", rtol 1e-6): ``wall_s`` (integration only, best of ``repeats``), ``steps``,
``freq_error_rel`` of the machine's frequency against a BDF rtol 1e-8 run over the excursion, and
``vflexp_s``: VFlexP's published time for the same run (Table A.5, an i7 at 2.8 GHz: not measured
here, so ``x_vflexp`` compares machines too). Quick mode runs case 3 only.

Plant scaling (``scaling()``, ``gridswarm bench --scaling``): the EMT plant alone on 1, 2, 5 and 10
copies of the 69-bus feeder joined at a common bus (69 to 690 buses, ``gridswarm.scenario.feeders``),
its wall time per simulated second, the nodal LU's fill-in and the exponent a of wall ~ buses^a; see
``scaling``'s docstring. ``--quick`` measures 1 and 2 feeders over 0.05 s.

Timing hygiene: the process is pinned to CPU 1 (``os.sched_setaffinity``) for the whole run when
that CPU exists, and the previous affinity restored afterwards. BLAS/OpenMP thread counts come from
the caller's environment (set ``OMP_NUM_THREADS=OPENBLAS_NUM_THREADS=1``); ``machine`` records them
and the load average at start: on this 2-vCPU VM a busy sibling slows kernels 1.5-2x.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import sys
import time

import numpy as np

from gridswarm.app.progress import Progress
from gridswarm.app.tables import table
from gridswarm.plant.levels import reduced, with_levels
from gridswarm.plant.model import Model, fd_jacobian
from gridswarm.plant.simulate import make_solver, simulate
from gridswarm.plant.solvers.adaptive import AdaptiveSolver
from gridswarm.scenario import load_scenario

DT_OUT = 1e-3  # output grid [s]
CHUNK = 10e-3  # co-simulation exchange interval of the chunked baseline [s]
BASE_OPTS = dict(method="BDF", rtol=1e-6, atol=1e-8)
REF_OPTS = dict(method="Radau", rtol=1e-9, atol=1e-11)
KEYS = (
    "name",
    "states",
    "step_s",
    "rtf",
    "wall_per_sim_s",
    "freq_error_pu",
    "p_error_pu",
    "freq_excursion_pu",
    "baseline_rtf",
    "baseline_chunked_rtf",
    "baseline_freq_error_pu",
    "baseline_p_error_pu",
    "reference",
)
REDUCED_KEYS = ("model_freq_error_pu", "model_p_error_pu", "model_freq_error_rel")


@dataclasses.dataclass
class Case:
    name: str
    system: object
    solver: str
    h: float
    duration: float
    events: list  # plant.scenario.Event, on the output grid
    full_ref: str | None = None  # case whose reference measures the model error
    ref: str = "radau"  # "radau", or "emt5us" where Radau on the whole run is too slow (> 60 s)


def cases(quick: bool = False) -> list[Case]:
    """The bench cases; ``quick`` shortens the runs to 0.3 s and moves the events to ~0.1 s."""
    s69, s3 = load_scenario("ieee69"), load_scenario("ch3_case1")
    sys3 = dataclasses.replace(s3.system, frame="fixed") if s3.system.frame != "fixed" else s3.system

    def timing(sc):
        dur = min(sc.run.duration, 2.0)
        evs = sorted((e for e in sc.events if 0 <= e.t <= dur), key=lambda e: e.t)
        if quick:
            scale, dur = 0.3 / dur, 0.3
            evs = [dataclasses.replace(e, t=max(round(e.t * scale, 2), 0.05)) for e in evs]
        evs = [dataclasses.replace(e, t=round(e.t / DT_OUT) * DT_OUT) for e in evs]
        return dur, evs

    d69, e69 = timing(s69)
    d3, e3 = timing(s3)
    return [
        Case("ieee69-full", s69.system, "emt", 1e-4, d69, e69, ref="emt5us"),
        Case(
            "ieee69-algebraic",
            with_levels(s69.system, lines="static", loads="static"),
            "emt",
            1e-4,
            d69,
            e69,
            ref="emt5us",
        ),
        Case("ieee69-reduced", reduced(s69.system), "reduced", 1e-3, d69, e69, full_ref="ieee69-full"),
        Case("ch3-case1", sys3, "auto", 1e-4, d3, e3),
    ]


# ---------------------------------------------------------------------------- helpers
def _grid(case: Case):
    n_out = int(round(case.duration / DT_OUT))
    grid = np.arange(n_out + 1) * DT_OUT
    bounds = [0] + [int(round(e.t / DT_OUT)) for e in case.events] + [n_out]
    return grid, bounds


def _outputs(model: Model, ts, xs) -> tuple[np.ndarray, np.ndarray]:
    ms = [model.measurements(t, x) for t, x in zip(ts, xs)]
    return np.array([m["freq"] for m in ms]), np.array([m["p"] for m in ms])


def _solver_run(case: Case, model: Model, x0: np.ndarray, h: float, measure: bool):
    """One solver run over the case; returns (wall of advance + apply_event, freq, p, x on the grid)."""
    grid, bounds = _grid(case)
    m = model.fresh()
    sol = make_solver(m, case.solver, h)
    sol.load_state(0.0, x0)
    spo = int(round(DT_OUT / h))
    wall = 0.0
    xs, fs, ps = [x0[None]], [], []
    if measure:
        f, p = _outputs(m, [0.0], [x0])
        fs.append(f), ps.append(p)
    for k, ev in enumerate(list(case.events) + [None]):
        n = bounds[k + 1] - bounds[k]
        if n > 0:
            tic = time.perf_counter()
            rec = sol.advance(n * spo, spo)
            wall += time.perf_counter() - tic
            t_rec, x_rec = rec.t, rec.x
            assert len(t_rec) == n and abs(t_rec[-1] - grid[bounds[k + 1]]) < 1e-9
            if measure:
                xs.append(x_rec)
                f, p = _outputs(m, t_rec, x_rec)  # before the event changes the network
                fs.append(f), ps.append(p)
        if ev is not None:
            tic = time.perf_counter()
            sol.apply_event(ev.action)
            wall += time.perf_counter() - tic
    if not measure:
        return wall, None, None, None
    return wall, np.concatenate(fs), np.concatenate(ps), np.concatenate(xs)


def jacobian_for(model: Model, kind: str):
    """jac(t, x) for solve_ivp: "fd" a dense central-difference Jacobian of Model.rhs
    (``fd_jacobian``), "exact" the model's exact Jacobian (``Model.jacobian``). scipy's own FD
    Jacobian scales its increments with atol, far below the rhs round-off for the near-zero states
    (see the module docstring), so neither baseline uses it."""
    return model.jacobian if kind == "exact" else (lambda t, x: fd_jacobian(model.rhs, t, x))


def _ivp_run(case: Case, model: Model, x0: np.ndarray, opts: dict, jac: str = "exact"):
    """solve_ivp (``plant.solvers.adaptive``) once per event-free segment, dense output on the grid,
    events by Model.apply_event between segments: (wall, freq, p, x, solve_ivp stats)."""
    m = model.fresh()
    sol = AdaptiveSolver(m, DT_OUT, jac=jacobian_for(m, jac), **opts)
    tr = simulate(m, case.duration, DT_OUT, sol, case.events, 1, x0)
    return tr.meta["wall_s"], tr.outputs["freq"], tr.outputs["p"], tr.x, sol.stats


def _chunked(case: Case, model: Model, x_ref: np.ndarray, pre: float, post: float, jac: str = "fd"):
    """solve_ivp BDF restarted every CHUNK s over a window around the first event.
    Returns (window (t0, t1), wall, freq and p at the chunk ends, their grid indices)."""
    grid, _ = _grid(case)
    t_ev = case.events[0].t if case.events else 0.0
    t0 = max(0.0, round((t_ev - pre) / CHUNK) * CHUNK)
    t1 = min(case.duration, t_ev + post) if case.events else min(case.duration, t0 + pre + post)
    m = model.fresh()
    for ev in case.events:  # events before the window: applied untimed
        if ev.t <= t0 - 1e-12:
            m.apply_event(ev.action, x_ref[0])
    x = x_ref[int(round(t0 / DT_OUT))].copy()
    marks = sorted(
        set(np.round(np.arange(t0, t1 + 1e-12, CHUNK), 9))
        | {round(t1, 9)}
        | {round(e.t, 9) for e in case.events if t0 < e.t < t1}
    )
    pending = [e for e in case.events if t0 - 1e-12 < e.t < t1]
    sol = AdaptiveSolver(m, DT_OUT, jac=jacobian_for(m, jac), **BASE_OPTS)
    sol.load_state(t0, x)
    wall, fs, ps, idx = 0.0, [], [], []
    for a, b in zip(marks[:-1], marks[1:]):
        while pending and pending[0].t <= a + 1e-12:
            ev = pending.pop(0)
            sol.apply_event(ev.action)
        tic = time.perf_counter()
        sol.advance(int(round((b - a) / DT_OUT)))  # one solve_ivp call: a co-simulation restart
        wall += time.perf_counter() - tic
        f, p = _outputs(m, [b], [sol.x])
        fs.append(f[0]), ps.append(p[0]), idx.append(int(round(b / DT_OUT)))
    return (t0, t1), wall, np.array(fs), np.array(ps), np.array(idx)


def _radau_check(case: Case, model: Model, x_r, f_r, p_r, before: float = 0.005, after: float = 0.015) -> dict:
    """Radau (the reference settings, exact jac) on a short window around the first
    event, started from the EMT reference state, against the EMT reference on the same grid."""
    grid, _ = _grid(case)
    ev = case.events[0]
    k0, ke = int(round((ev.t - before) / DT_OUT)), int(round(ev.t / DT_OUT))
    k1 = int(round((ev.t + after) / DT_OUT))
    m = model.fresh()
    sol = AdaptiveSolver(m, DT_OUT, **REF_OPTS)
    sol.load_state(grid[k0], x_r[k0])
    tic = time.perf_counter()
    r1 = sol.advance(ke - k0, 1)
    f1, p1 = _outputs(m, np.r_[grid[k0], r1.t], np.vstack([x_r[k0], r1.x]))
    sol.apply_event(ev.action)
    r2 = sol.advance(k1 - ke, 1)
    f2, p2 = _outputs(m, r2.t, r2.x)
    f, p = np.concatenate([f1, f2]), np.concatenate([p1, p2])
    return dict(
        window_s=[float(grid[k0]), float(grid[k1])],
        method="Radau rtol=1e-9 atol=1e-11 from the EMT 5 us state",
        freq_diff_pu=_err(f, f_r[k0 : k1 + 1]),
        p_diff_pu=_err(p, p_r[k0 : k1 + 1]),
        wall_s=time.perf_counter() - tic,
        nfev=sol.stats["nfev"],
        njev=sol.stats["njev"],
    )


def _err(a, b) -> float:
    return float(np.max(np.abs(a - b)))


def _machine() -> dict:
    import numba
    import scipy

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), cpu)
    except OSError:
        pass
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    return dict(
        cpu=cpu,
        n_cpus=os.cpu_count(),
        platform=platform.platform(),
        python=sys.version.split()[0],
        numpy=np.__version__,
        scipy=scipy.__version__,
        numba=numba.__version__,
        threads={
            k: os.environ.get(k)
            for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")
        },
        loadavg_at_start=load,
    )


# ---------------------------------------------------------------------------- the bench
VFLEXP_S = {"appA_case1_exact": 12.312, "appA_case2_exact": 15.953, "appA_case3_exact": 11.687}  # Table A.5


def _adaptive_run(sc, model: Model, x0: np.ndarray, **opts):
    """One variable-step BDF run of ``sc`` (solver options ``opts``): (trajectory, solver)."""
    sol = AdaptiveSolver(model.fresh(), sc.run.step, **opts)
    return simulate(model, sc.run.duration, sc.run.step, sol, sc.events, sc.run.record_every, x0), sol


def appendix_a(quick: bool = False, repeats: int = 3) -> list[dict]:
    """The 50-s Appendix A runs against VFlexP's published times (module docstring)."""
    from gridswarm.scenario import resolve_scenario

    out = []
    names = ["appA_case3_exact"] if quick else list(VFLEXP_S)
    with Progress("Appendix A runs", len(names), "cases") as bar:
        for name in names:
            bar.doing(name)
            sc = load_scenario(resolve_scenario(name))
            model = Model(sc.system)
            x0 = model.initial_state()

            ref, _ = _adaptive_run(sc, model, x0, rtol=1e-8, atol=1e-10)
            runs = [_adaptive_run(sc, model, x0) for _ in range(repeats)]
            tr, sol = min(runs, key=lambda r: r[0].meta["wall_s"])
            f, f_ref = tr.outputs["sg.freq"][:, 0], ref.outputs["sg.freq"][:, 0]
            exc = float(np.max(np.abs(f_ref - f_ref[0])))
            wall = tr.meta["wall_s"]
            out.append(
                dict(
                    name=name,
                    states=model.n,
                    method=sol.method,
                    rtol=sol.rtol,
                    duration_s=sc.run.duration,
                    wall_s=wall,
                    steps=sol.stats["steps"],
                    jacobians=sol.stats["njev"],
                    freq_error_rel=float(np.max(np.abs(f - f_ref))) / exc,
                    freq_excursion_pu=exc,
                    vflexp_s=VFLEXP_S[name],
                    x_vflexp=VFLEXP_S[name] / wall,
                )
            )
            bar.advance()
    return out


def pin_to_cpu1(machine: dict) -> set[int] | None:
    """Pin this process to CPU 1 when it may run there (noted in ``machine``); the affinity to
    restore afterwards (None where affinity is not available)."""
    old = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    machine["pinned_cpu"] = None
    if old is not None and 1 in old:
        os.sched_setaffinity(0, {1})
        machine["pinned_cpu"] = 1
    return old


def run(quick: bool = False, repeats: int = 3, names: list[str] | None = None) -> dict:
    """Measure every case (or only ``names``); see the module docstring for the contract."""
    repeats = 1 if quick else max(1, int(repeats))
    tic_all = time.perf_counter()
    machine = _machine()
    old_aff = pin_to_cpu1(machine)
    refs: dict = {}
    out = []
    todo = [
        case
        for case in cases(quick)
        if names is None or case.name in names or any(c.full_ref == case.name for c in cases(quick) if c.name in names)
    ]
    try:
        with Progress("plant bench", len(todo), "cases") as bar:
            for case in todo:
                bar.doing(case.name)
                res = _run_case(case, quick, repeats, refs)
                if names is None or case.name in names:
                    out.append(res)
                bar.advance()
        appx = appendix_a(quick, repeats) if names is None else []
    finally:
        if old_aff is not None:
            os.sched_setaffinity(0, old_aff)
    return dict(
        machine=machine,
        quick=quick,
        repeats=repeats,
        bench_wall_s=time.perf_counter() - tic_all,
        cases=out,
        appendix_a=appx,
    )


def _run_case(case: Case, quick: bool, repeats: int, refs: dict) -> dict:
    tic_case = time.perf_counter()
    model = Model(case.system)
    x0 = model.initial_state()
    # --- solver: warm-up (compile + trajectory for the errors), then best of `repeats`
    _, f_s, p_s, _ = _solver_run(case, model, x0, case.h, measure=True)
    sim_name = make_solver(model.fresh(), case.solver, case.h).name
    walls = [_solver_run(case, model, x0, case.h, measure=False)[0] for _ in range(repeats)]
    wall = min(walls)
    # --- reference
    tic = time.perf_counter()
    if quick:
        h_ref = case.h / 10
        _, f_r, p_r, x_r = _solver_run(case, model, x0, h_ref, measure=True)
        ref_name, ref_stats = f"{sim_name} h={h_ref:g} s", {}
    elif case.ref == "emt5us":
        _, f_r, p_r, x_r = _solver_run(case, model, x0, 5e-6, measure=True)
        ref_name, ref_stats = f"{sim_name} h=5e-06 s (Radau on the whole run > 60 s; see reference_check)", {}
    else:
        _, f_r, p_r, x_r, ref_stats = _ivp_run(case, model, x0, REF_OPTS, jac="exact")
        ref_name = "solve_ivp Radau rtol=1e-9 atol=1e-11 on Model.rhs (exact jac)"
    ref_wall = time.perf_counter() - tic
    check = None
    if case.ref == "emt5us" and not quick and case.events:
        check = _radau_check(case, model, x_r, f_r, p_r)
    refs[case.name] = (f_r, p_r)
    excursion = float(np.max(np.abs(f_r - 1.0)))
    # --- baseline, driven once
    b_walls, b_out = [], None
    for _ in range(repeats):
        w, f_b, p_b, _, b_stats = _ivp_run(case, model, x0, BASE_OPTS, jac="fd")
        b_walls.append(w)
        b_out = b_out or (f_b, p_b, b_stats)
        if w > 30.0:
            break
    f_b, p_b, b_stats = b_out
    e_wall = min(_ivp_run(case, model, x0, BASE_OPTS, jac="exact")[0] for _ in range(repeats))
    # --- the same BDF with scipy's built-in FD Jacobian, on a short steady-state window only
    t_spec = 0.01 if quick else 0.05
    spec = AdaptiveSolver(model.fresh(), t_spec, jac=None, **BASE_OPTS)
    spec.load_state(0.0, x0)
    tic = time.perf_counter()
    spec.advance(1)
    spec_wall = time.perf_counter() - tic
    spec_stats = spec.stats
    # --- baseline restarted every 10 ms, on a window
    pre, post = (0.05, 0.05) if quick else (0.1, 0.2)
    c_walls = []
    for _ in range(repeats):
        win, w, f_c, p_c, idx = _chunked(case, model, x_r, pre, post)
        c_walls.append(w)
    c_wall = min(c_walls)
    ce_wall = min(_chunked(case, model, x_r, pre, post, jac="exact")[1] for _ in range(repeats))
    rtf = case.duration / wall
    res = dict(
        name=case.name,
        states=model.n,
        solver=sim_name,
        step_s=case.h,
        duration_s=case.duration,
        events=[dict(t=e.t, kind=e.kind, target=e.target, params=e.params) for e in case.events],
        rtf=rtf,
        wall_per_sim_s=1.0 / rtf,
        wall_s=wall,
        wall_s_all=walls,
        freq_error_pu=_err(f_s, f_r),
        p_error_pu=_err(p_s, p_r),
        freq_excursion_pu=excursion,
        freq_error_rel=_err(f_s, f_r) / excursion,
        baseline_rtf=case.duration / min(b_walls),
        baseline_wall_s=min(b_walls),
        baseline_stats=b_stats,
        baseline_freq_error_pu=_err(f_b, f_r),
        baseline_p_error_pu=_err(p_b, p_r),
        baseline_chunked_rtf=(win[1] - win[0]) / c_wall,
        baseline_chunked_window_s=list(win),
        baseline_chunked_wall_s=c_wall,
        baseline_exact_jac_rtf=case.duration / e_wall,
        baseline_exact_jac_chunked_rtf=(win[1] - win[0]) / ce_wall,
        baseline_chunked_freq_error_pu=_err(f_c, f_r[idx]),
        baseline_chunked_p_error_pu=_err(p_c, p_r[idx]),
        baseline_scipy_fd_rtf=t_spec / spec_wall,
        baseline_scipy_fd_window_s=[0.0, t_spec],
        baseline_scipy_fd_stats=spec_stats,
        reference=ref_name,
        reference_check=check,
        reference_wall_s=ref_wall,
        reference_stats=ref_stats,
    )
    res["speedup_vs_baseline"] = res["rtf"] / res["baseline_rtf"]
    res["speedup_vs_chunked"] = res["rtf"] / res["baseline_chunked_rtf"]
    if case.full_ref is not None:
        f_full, p_full = refs[case.full_ref]
        res["model_reference"] = case.full_ref
        res["model_freq_error_pu"] = _err(f_s, f_full)
        res["model_p_error_pu"] = _err(p_s, p_full)
        res["model_freq_error_rel"] = res["model_freq_error_pu"] / float(np.max(np.abs(f_full - 1.0)))
    res["case_wall_s"] = time.perf_counter() - tic_case
    return res


# ---------------------------------------------------------------------------- plant scaling
SCALING_FEEDERS = (1, 2, 5, 10)  # 69, 138, 345, 690 buses


def scaling(
    feeders: tuple[int, ...] = SCALING_FEEDERS, duration: float = 0.5, repeats: int = 3, h: float = 1e-4
) -> dict:
    """The plant's cost against its size: n copies of the 69-bus feeder at a common bus
    (``gridswarm.scenario.feeders``; n = 10 is the shipped ``ieee69x10``), the EMT solver at step
    ``h``, the plant alone (no middleware), at its power-flow steady state without events.

    Per size: ``wall_per_sim_s`` is the wall time of ``advance`` over ``duration`` simulated seconds
    (state recorded on the 1 ms grid, as in the cases above) / ``duration``, best of ``repeats``
    after one untimed warm-up run; model set-up, the initial state (the power flow, without the
    least-squares polish of ``Model.initial_state``: it does not change the cost of a step) and the
    solver's construction are outside the timer. ``lu_nnz``, ``y_nnz`` and ``fill_in`` =
    lu_nnz - (y_nnz + nodes) describe the kernel's nodal LU (0: no fill-in). ``exponent`` is the
    least-squares slope a of log(wall_per_sim_s) = a log(buses) + b."""
    import tempfile
    from pathlib import Path

    from gridswarm.scenario import feeders as fd

    machine = _machine()
    old_aff = pin_to_cpu1(machine)
    rows = []
    n_steps = int(round(duration / h))
    rec = max(1, int(round(DT_OUT / h)))
    try:
        with (
            tempfile.TemporaryDirectory(prefix="gs-scaling-") as tmp,
            Progress("plant scaling", len(feeders), "sizes") as bar,
        ):
            for n in feeders:
                bar.doing(f"{n} feeders")
                sc = load_scenario(fd.write(n, Path(tmp)))
                tic = time.perf_counter()
                model = Model(sc.system)
                x0 = model.initial_state(polish=False)
                sol = make_solver(model, "emt", h)
                setup = time.perf_counter() - tic
                walls = []
                for _ in range(1 + max(1, int(repeats))):
                    sol.load_state(0.0, x0)
                    tic = time.perf_counter()
                    sol.advance(n_steps, rec)
                    walls.append(time.perf_counter() - tic)
                wall = min(walls[1:])
                freq = np.asarray(sol.measure()["freq"])
                rows.append(
                    dict(
                        feeders=n,
                        buses=sc.system.net.n_bus,
                        gfr=len(sc.system.gfr.names),
                        states=model.n,
                        nodes=sol.k_nbus,
                        lu_nnz=int(sol.nnz),
                        y_nnz=int(sol.y_nnz),
                        fill_in=int(sol.nnz - sol.y_nnz - sol.k_nbus),
                        steps=n_steps,
                        wall_s=wall,
                        wall_s_all=walls[1:],
                        wall_per_sim_s=wall / duration,
                        us_per_step=wall / n_steps * 1e6,
                        rtf=duration / wall,
                        setup_s=setup,
                        max_freq_dev_pu=float(np.max(np.abs(freq - 1.0))),
                    )
                )
                bar.advance()
    finally:
        if old_aff is not None:
            os.sched_setaffinity(0, old_aff)
    x = np.log([r["buses"] for r in rows])
    y = np.log([r["wall_per_sim_s"] for r in rows])
    a, b = np.polyfit(x, y, 1) if len(rows) > 1 else (float("nan"), float("nan"))
    return dict(
        machine=machine,
        solver="emt",
        step_s=h,
        duration_s=duration,
        repeats=max(1, int(repeats)),
        sizes=rows,
        exponent=float(a),
        fit="wall_per_sim_s = exp(intercept) * buses ** exponent (least squares in log-log)",
        intercept=float(b),
    )


def _threads(machine: dict) -> str:
    """The thread settings the bench ran with, e.g. "OMP_NUM_THREADS=1" ("threads unset": none)."""
    set_ = [f"{k}={v}" for k, v in machine["threads"].items() if v is not None]
    return ", ".join(set_) or "threads unset"


def _load(machine: dict) -> str:
    """The 1, 5 and 15 minute load averages."""
    load = machine["loadavg_at_start"]
    return "unknown" if load is None else " / ".join(f"{x:.2f}" for x in load)


def format_scaling(result: dict) -> str:
    m = result["machine"]
    lines = [
        f"plant scaling: EMT, h = {result['step_s'] * 1e6:g} us, {result['duration_s']:g} s steady state, "
        f"best of {result['repeats']}; {m['cpu']}, pinned to {m['pinned_cpu']}, load at start {_load(m)}",
        f"{'feeders':>7} {'buses':>6} {'GFr':>4} {'states':>6} {'LU nnz':>7} {'fill-in':>7} {'us/step':>8} "
        f"{'ms/sim s':>9} {'rtf':>7} {'set-up s':>8}",
    ]
    for r in result["sizes"]:
        lines.append(
            f"{r['feeders']:>7} {r['buses']:>6} {r['gfr']:>4} {r['states']:>6} {r['lu_nnz']:>7} {r['fill_in']:>7} "
            f"{r['us_per_step']:>8.2f} {r['wall_per_sim_s'] * 1e3:>9.2f} {r['rtf']:>7.1f} {r['setup_s']:>8.2f}"
        )
    lines.append(f"wall per simulated second ~ buses^{result['exponent']:.3f} (least-squares fit in log-log)")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- report
HIGHER_IS_BETTER = ("rtf", "speedup_vs_baseline", "speedup_vs_chunked")  # the other targets are upper bounds
TARGETS = {  # the project's speed targets for the plant
    "ieee69-full": dict(
        rtf=50, freq_error_pu=1e-7, freq_error_rel=5e-3, p_error_pu=1e-4, speedup_vs_baseline=5, speedup_vs_chunked=100
    ),
    "ieee69-reduced": dict(rtf=400),
}


def check_targets(result: dict) -> list[tuple[str, str, float, float, bool]]:
    """(case, key, value, target, met) for every target of a case present in ``result``."""
    rows = []
    for c in result["cases"]:
        for key, tgt in TARGETS.get(c["name"], {}).items():
            val = c[key]
            met = val >= tgt if key in HIGHER_IS_BETTER else val <= tgt
            rows.append((c["name"], key, val, tgt, met))
    return rows


def format_table(result: dict) -> str:
    m = result["machine"]
    lines = [
        f"plant bench ({'quick' if result.get('quick') else 'full'}, best of {result.get('repeats')}): "
        f"{m['cpu']}, {m['n_cpus']} cpu, pinned to {m['pinned_cpu']}; python {m['python']}, numpy "
        f"{m['numpy']}, scipy {m['scipy']}, numba {m['numba']}; {_threads(m)}; "
        f"load at start {_load(m)}; bench wall {result.get('bench_wall_s', float('nan')):.1f} s"
    ]
    hdr = (
        f"{'case':<17} {'states':>6} {'solver':>7} {'h':>7} {'rtf':>8} {'ms/sim s':>9} {'err w':>9} "
        f"{'err w/exc':>9} {'err p':>9} {'excursion':>9} {'BDF rtf':>8} {'x BDF':>7} {'BDF10ms':>8} "
        f"{'x 10ms':>7} {'BDF err w':>9} {'BDF err p':>9}"
    )
    lines += [hdr, "-" * len(hdr)]
    for c in result["cases"]:
        lines.append(
            f"{c['name']:<17} {c['states']:>6} {c['solver']:>7} {c['step_s'] * 1e6:>5.0f}us {c['rtf']:>8.1f} "
            f"{c['wall_per_sim_s'] * 1e3:>9.2f} {c['freq_error_pu']:>9.2e} {c['freq_error_rel']:>9.2e} "
            f"{c['p_error_pu']:>9.2e} {c['freq_excursion_pu']:>9.2e} {c['baseline_rtf']:>8.2f} "
            f"{c['speedup_vs_baseline']:>7.1f} {c['baseline_chunked_rtf']:>8.3f} {c['speedup_vs_chunked']:>7.0f} "
            f"{c['baseline_freq_error_pu']:>9.2e} {c['baseline_p_error_pu']:>9.2e}"
        )
    lines.append("")
    for c in result["cases"]:
        w = c["baseline_chunked_window_s"]
        extra = (
            f"; model error vs {c['model_reference']} reference: w {c['model_freq_error_pu']:.2e} pu "
            f"({100 * c['model_freq_error_rel']:.1f} % of excursion), p {c['model_p_error_pu']:.2e} pu"
            if "model_freq_error_pu" in c
            else ""
        )
        chk = c.get("reference_check")
        if chk:
            extra += (
                f"; Radau check on {chk['window_s'][0]:.3f}-{chk['window_s'][1]:.3f} s: differs from the reference "
                f"by {chk['freq_diff_pu']:.1e} pu in w, {chk['p_diff_pu']:.1e} pu in p"
            )
        extra += (
            f"; with the exact Jacobian BDF runs at rtf {c['baseline_exact_jac_rtf']:.3g} once "
            f"(x {c['rtf'] / c['baseline_exact_jac_rtf']:.1f}) and {c['baseline_exact_jac_chunked_rtf']:.3g} "
            f"every 10 ms (x {c['rtf'] / c['baseline_exact_jac_chunked_rtf']:.0f})"
        )
        lines.append(
            f"{c['name']}: {c['duration_s']:g} s, reference {c['reference']} ({c['reference_wall_s']:.1f} s); "
            f"chunked BDF timed on {w[0]:.2f}-{w[1]:.2f} s; BDF with scipy's own FD Jacobian rtf "
            f"{c['baseline_scipy_fd_rtf']:.3g} (steady 0-{c['baseline_scipy_fd_window_s'][1]:g} s, "
            f"{c['baseline_scipy_fd_stats']['njev']} Jacobians){extra}"
        )
    if result.get("appendix_a"):
        lines += [
            "",
            "Appendix A, 50-s runs (Table A.5; VFlexP's times are published ones, i7 2.8 GHz, not measured here):",
        ]
        for a in result["appendix_a"]:
            lines.append(
                f"  {a['name']:<17} {a['states']:>3} states  {a['method']} rtol {a['rtol']:g}: "
                f"wall {a['wall_s']:.2f} s, {a['steps']} steps, freq error {a['freq_error_rel']:.1e} of the "
                f"{a['freq_excursion_pu']:.2e} pu excursion; VFlexP {a['vflexp_s']:.3f} s (x {a['x_vflexp']:.1f})"
            )
    rows = check_targets(result)
    if rows:
        lines += ["", "the plant's targets (docs/benchmarks.md, Reproducing):"]
        lines += table(
            ["case", "measure", "value", "target", "met"],
            [
                [n, k, f"{v:.3g}", f"{'>=' if k in HIGHER_IS_BETTER else '<='} {t:g}", "yes" if ok else "NO"]
                for n, k, v, t, ok in rows
            ],
        )
    return "\n".join(lines)


if __name__ == "__main__":  # python -m gridswarm.app.bench [--quick] [json path]
    import json

    args = sys.argv[1:]
    r = run(quick="--quick" in args)
    print(format_table(r))
    paths = [a for a in args if not a.startswith("--")]
    if paths:
        with open(paths[0], "w") as fh:
            json.dump(r, fh, indent=1)
