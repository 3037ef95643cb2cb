"""Run the plant alone: pick a solver, apply timed events, record trajectories, save and plot.

``simulate(model, ...)`` returns a ``Trajectory`` (states with names, every device's outputs, times).
``Trajectory.save`` writes one NPZ a researcher loads with ``np.load(path)``: arrays ``t`` [s],
``x`` (samples x states), ``state_names``, ``converter_names`` and one array per output of
``Model.measurements``: the grid-forming converters' freq, v, p_f, q_f (filtered P, Q), p, q
(instantaneous), v_pcc [pu], theta_pcc
[rad], w_star, e_star [pu] (samples x converters), and the other devices' prefixed with their kind
("sg.freq", "gfl.p", "dc.v", ...: samples x devices of that kind, in case order).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .model import Model
from .solvers import Solver, adaptive, emt, implicit, reduced

# Plot panels: (label, GFr output, the other AC devices' output suffix)
PANELS = (("frequency [Hz]", "freq", "freq"), ("|v| [pu]", "v", "v"), ("P [pu]", "p_f", "p"), ("Q [pu]", "q_f", "q"))
AC_DEVICES = ("sg", "gfl", "grid")


def make_solver(model: Model, name: str = "auto", h: float = 1e-4) -> Solver:
    """ "emt" (nodal, compiled), "reduced" (Kron-reduced network, compiled RK4), "implicit" (any
    model, fixed step), "adaptive" (any model, variable-step BDF: long offline runs), or "auto": the
    fastest fixed-step solver that supports the model."""
    if name == "auto":
        name = "reduced" if reduced.supports(model) is None else "emt" if emt.supports(model) is None else "implicit"
    if name == "emt":
        return emt.EmtSolver(model, h)
    if name == "reduced":
        return reduced.ReducedSolver(model, h)
    if name == "implicit":
        return implicit.ImplicitSolver(model, h)
    if name == "adaptive":
        return adaptive.AdaptiveSolver(model, h)
    raise ValueError(f"unknown solver {name!r}; use auto, emt, reduced, implicit or adaptive")


@dataclass
class Trajectory:
    t: np.ndarray
    x: np.ndarray
    state_names: list[str]
    converter_names: list[str]
    outputs: dict[str, np.ndarray]
    meta: dict = field(default_factory=dict)
    device_names: dict[str, list[str]] = field(default_factory=dict)  # kind -> names, in case order

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {
            "t": self.t,
            "x": self.x,
            "state_names": np.array(self.state_names),
            "converter_names": np.array(self.converter_names),
        } | self.outputs
        # numpy's stub checks **kwds against its keyword allow_pickle: bool as well
        np.savez_compressed(path, **arrays)  # type: ignore[arg-type]
        return path

    def series(self, gfr_key: str, suffix: str) -> list[tuple[str, np.ndarray]]:
        """(label, samples) of one quantity for every AC device: the GFr's ``gfr_key`` (|v_o|,
        filtered P, Q) and the other devices' "<kind>.<suffix>" (terminal values)."""
        out = [
            (name, self.outputs[gfr_key][:, k])
            for k, name in enumerate(self.converter_names)
            if gfr_key in self.outputs
        ]
        for kind in AC_DEVICES:
            arr = self.outputs.get(f"{kind}.{suffix}")
            names = self.device_names.get(kind, [])
            if arr is not None:
                out += [(names[k] if k < len(names) else f"{kind}{k + 1}", arr[:, k]) for k in range(arr.shape[1])]
        return out

    def plot(self, path: str | Path) -> Path:
        """The standard four panels (frequency, voltage, P, Q of every AC source: the grid-forming
        converters, machines, grid-following converters, the main grid), plus the DC bus voltages of
        a hybrid case, as PNG."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        panels = [(label, self.series(g, sfx)) for label, g, sfx in PANELS]
        if "dc.v" in self.outputs:
            panels.append(("DC voltage [pu]", [(f"DC bus {k + 1}", v) for k, v in enumerate(self.outputs["dc.v"].T)]))
        fig, axes = plt.subplots(len(panels), 1, sharex=True, figsize=(8, 2.25 * len(panels)))
        f_b = self.meta.get("f_hz", 50.0)
        for ax, (label, lines) in zip(axes, panels):
            for name, y in lines:
                ax.plot(self.t, y * (f_b if label.startswith("frequency") else 1.0), label=name, lw=1)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            if lines:
                ax.legend(ncol=min(len(lines), 7), fontsize=7, loc="best")
        axes[-1].set_xlabel("time [s]")
        fig.suptitle(self.meta.get("case", ""))
        fig.tight_layout()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return path


def simulate(
    model: Model,
    duration: float,
    h: float = 1e-4,
    solver: str | Solver = "auto",
    events: Iterable = (),
    record_every: int = 10,
    x0: np.ndarray | None = None,
    progress: Callable[[float], None] | None = None,
) -> Trajectory:
    """Integrate ``model`` from ``x0`` (default: the power-flow initial state) for ``duration`` s.

    ``solver``: a name for ``make_solver`` or a solver object set up on a model of its own (its
    options chosen by the caller). ``events``: objects with t [s] and action (plant/events.py),
    such as gridswarm.scenario.Event; each is applied at the step nearest its time. ``meta['wall_s']`` is the
    integration wall time (recording excluded). ``progress(t)``, if given, hears the simulated time
    [s] about a hundred times a run (the solver advances in chunks of whole recording intervals,
    which records the same samples as one call).
    """
    x0 = model.initial_state() if x0 is None else x0
    if isinstance(solver, str):
        if events:
            model = model.fresh()  # events change the network of the model they act on
        sol = make_solver(model, solver, h)
    else:
        sol, model = solver, solver.model
    sol.load_state(0.0, x0)
    n_total = int(round(duration / h))
    marks = sorted(events, key=lambda e: e.t)
    for ev in marks:
        if ev.t < 0 or ev.t > duration:
            raise ValueError(f"event at t = {ev.t} s lies outside the run (0 .. {duration} s)")
    # Outputs come from the model's measurement equations, outside the timed part, and before each
    # event changes the network they are evaluated on.
    ts, xs, samples = [np.zeros(1)], [x0[None]], [model.measurements(0.0, x0)]
    wall, step = 0.0, 0
    chunk = record_every * max(1, n_total // (100 * record_every)) if progress else n_total
    for ev in list(marks) + [None]:
        stop = n_total if ev is None else int(round(ev.t / h))
        while stop > step:
            n = min(stop - step, chunk)
            tic = time.perf_counter()
            rec = sol.advance(n, record_every)
            wall += time.perf_counter() - tic
            ts.append(rec.t)
            xs.append(rec.x)
            samples += [model.measurements(tk, xk) for tk, xk in zip(rec.t, rec.x)]
            step += n
            if progress is not None:
                progress(step * h)
        if ev is not None:
            tic = time.perf_counter()
            sol.apply_event(ev.action)
            wall += time.perf_counter() - tic
    t, x = np.concatenate(ts), np.concatenate(xs)
    outputs = {k: np.array([s[k] for s in samples]) for k in samples[0]}
    names = list(model.gfr.names) if model.gfr is not None else []
    meta = dict(
        case=model.system.name,
        solver=sol.name,
        step_s=h,
        duration_s=duration,
        wall_s=wall,
        rtf=duration / wall if wall > 0 else float("inf"),
        f_hz=model.bases.f_hz,
    )
    return Trajectory(t, x, model.state_names(), names, outputs, meta, {b.kind: list(b.names) for b in model.blocks})
