"""Run the plant alone: pick a solver, apply timed events, record trajectories, save and plot.

``simulate(model, ...)`` returns a ``Trajectory`` (states with names, per-converter outputs, times).
``Trajectory.save`` writes one NPZ a researcher loads with ``np.load(path)``: arrays ``t`` [s],
``x`` (samples x states), ``state_names``, ``converter_names`` and one array per output
(samples x converters): freq, v, P, Q, p, q, v_pcc [pu], theta_pcc [rad], w_star, e_star [pu].
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from plant.model import Model
from plant.solvers import emt, implicit, reduced

OUTPUTS = ("freq", "v", "P", "Q", "p", "q", "v_pcc", "theta_pcc", "w_star", "e_star")


def make_solver(model: Model, name: str = "auto", h: float = 1e-4):
    """"emt" (nodal, compiled), "reduced" (Kron-reduced network, compiled RK4), "implicit" (any
    model), or "auto": the fastest solver that supports the model."""
    if name == "auto":
        name = "reduced" if reduced.supports(model) is None else "emt" if emt.supports(model) is None else "implicit"
    if name == "emt":
        return emt.EmtSolver(model, h)
    if name == "reduced":
        return reduced.ReducedSolver(model, h)
    if name == "implicit":
        return implicit.ImplicitSolver(model, h)
    raise ValueError(f"unknown solver {name!r}; use auto, emt, reduced or implicit")


@dataclass
class Trajectory:
    t: np.ndarray
    x: np.ndarray
    state_names: list[str]
    converter_names: list[str]
    outputs: dict[str, np.ndarray]
    meta: dict = field(default_factory=dict)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, t=self.t, x=self.x, state_names=np.array(self.state_names),
                            converter_names=np.array(self.converter_names), **self.outputs)
        return path

    def plot(self, path: str | Path) -> Path:
        """The standard four panels (frequency, voltage, P, Q of every converter) as PNG."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(4, 1, sharex=True, figsize=(8, 9))
        f_b = self.meta.get("f_hz", 50.0)
        panels = (("freq", f_b, "frequency [Hz]"), ("v", 1.0, "|v_o| [pu]"), ("P", 1.0, "P_f [pu]"),
                  ("Q", 1.0, "Q_f [pu]"))
        for ax, (key, scale, label) in zip(axes, panels):
            for k, name in enumerate(self.converter_names):
                ax.plot(self.t, self.outputs[key][:, k] * scale, label=name, lw=1)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        axes[0].legend(ncol=min(len(self.converter_names), 7), fontsize=7, loc="best")
        axes[-1].set_xlabel("time [s]")
        fig.suptitle(self.meta.get("case", ""))
        fig.tight_layout()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return path


def simulate(model: Model, duration: float, h: float = 1e-4, solver: str = "auto", events=(),
             record_every: int = 10, x0: np.ndarray | None = None) -> Trajectory:
    """Integrate ``model`` from ``x0`` (default: the power-flow initial state) for ``duration`` s.

    ``events``: objects with t [s], kind, target, params (plant.scenario.Event); each is applied at
    the step nearest its time. ``meta['wall_s']`` is the integration wall time (recording excluded).
    """
    x0 = model.initial_state() if x0 is None else x0
    if events:
        model = model.fresh()  # events change the network of the model they act on
    sol = make_solver(model, solver, h)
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
    for ev in list(marks) + [None]:
        stop = n_total if ev is None else int(round(ev.t / h))
        if stop > step:
            tic = time.perf_counter()
            rec = sol.advance(stop - step, record_every)
            wall += time.perf_counter() - tic
            ts.append(rec.t), xs.append(rec.x)
            samples += [model.measurements(tk, xk) for tk, xk in zip(rec.t, rec.x)]
            step = stop
        if ev is not None:
            tic = time.perf_counter()
            sol.apply_event(ev.kind, ev.target, ev.params)
            wall += time.perf_counter() - tic
    t, x = np.concatenate(ts), np.concatenate(xs)
    outputs = {k: np.array([s[k] for s in samples]) for k in OUTPUTS if k in samples[0]}
    names = list(model.gfr.names) if model.gfr is not None else []
    meta = dict(case=model.system.name, solver=sol.name, step_s=h, duration_s=duration, wall_s=wall,
                rtf=duration / wall if wall > 0 else float("inf"), f_hz=model.bases.f_hz)
    return Trajectory(t, x, model.state_names(), names, outputs, meta)
