"""The Python API, ``import gridswarm as gs`` (docs/api.md): the jobs of the command line as
functions that return what the verbs' ``--json`` prints. The CLI calls these same functions.

* ``gs.list_scenarios()``: the shipped scenarios (name, description, extends, path);
* ``gs.load_scenario(name_or_path, overrides={"links.delay_s": 0.05})``: a validated ``Scenario``;
* ``gs.run(scenario, mode="lockstep" | "realtime" | "reference", duration=..., out=None)`` ->
  :class:`RunResult` (``.summary``, ``.measurements()``, ``.mcap``);
* ``gs.simulate``, ``gs.powerflow``, ``gs.dispatch``: the plant alone, the power flow, the
  offline economic dispatch;
* ``gs.sweep``: a family of runs on Dask (gridswarm/app/sweep.py).

A ``scenario`` argument is a ``Scenario`` or a name or path. Suspect operating points (bus
voltages outside 0.9-1.1 pu, unserved loads) are :class:`OperatingPointWarning` warnings; bad
input raises ``gridswarm.errors.InputError`` (a ``ScenarioError`` for a scenario), a job that
cannot finish ``RunError``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np

from gridswarm.app.progress import Progress
from gridswarm.errors import InputError, RunError
from gridswarm.scenario import Scenario
from gridswarm.scenario import load_scenario as _load
from gridswarm.scenario.source import shipped_scenarios

MODES = ("lockstep", "realtime", "reference")
# Meas field -> column of RunResult.measurements(), the unit in the name (docs/wire.md, Meas)
MEASURED = {
    "freq": "freq_pu",
    "v": "v_pu",
    "p_f": "p_f_pu",
    "q_f": "q_f_pu",
    "v_pcc": "v_pcc_pu",
    "theta_pcc": "theta_pcc_rad",
    "theta_o": "theta_o_rad",
    "w_star": "w_star_pu",
    "e_star": "e_star_pu",
    "in_service": "in_service",
    "pcc_closed": "pcc_closed",
}


class OperatingPointWarning(UserWarning):
    """A legal but suspect power-flow operating point (gridswarm.plant.checks)."""


def list_scenarios() -> list[dict]:
    """The shipped scenarios: [{"name", "description", "extends", "path"}], by name."""
    return shipped_scenarios()


def load_scenario(scenario: str | Path | Scenario, overrides: dict | None = None) -> Scenario:
    """A scenario file, a shipped name or a ``Scenario``, with ``overrides`` (dotted path -> value,
    as ``--set``) applied after ``extends`` and validated like the file."""
    return _load(scenario, overrides)


def _warn_operating_point(system, result=None, *, required: bool = False) -> None:
    """Warn about a legal but suspect power-flow operating point (low voltages, unserved loads);
    with ``required``, an InputError when there is none (before a run starts anything: the plant
    would fail on it)."""
    from gridswarm.plant import powerflow
    from gridswarm.plant.checks import operating_point_warnings

    result = result if result is not None else powerflow.solve(system)
    if result.converged:
        for line in operating_point_warnings(system, result):
            warnings.warn(line, OperatingPointWarning, stacklevel=3)
    elif required:
        raise InputError(
            f"{system.name}: the power flow did not converge in {result.iterations} iterations (largest "
            f"mismatch {result.mismatch:.3g} pu): no operating point to start from; check the loads"
        )


def powerflow(scenario: str | Path | Scenario, slack_only: bool = False) -> dict:
    """The Newton power flow of the scenario's network: ``gridswarm powerflow --json``'s dict.
    RunError if it does not converge."""
    from gridswarm.plant import powerflow as pf

    system = load_scenario(scenario).needs_system()
    if slack_only:
        system = pf.slack_only(system)
    result = pf.solve(system)
    if not result.converged:
        raise RunError(
            f"{system.name}: the power flow did not converge in {result.iterations} iterations "
            f"(largest mismatch {result.mismatch:.3g} pu)"
        )
    _warn_operating_point(system, result)
    return pf.report(system, result)


def simulate(
    scenario: str | Path | Scenario,
    duration: float | None = None,
    step: float | None = None,
    solver: str | None = None,
    out: Path | None = None,
    plot: Path | None = None,
) -> dict:
    """The plant alone (no middleware, no control above droop) over the scenario's [[events]]:
    ``gridswarm simulate --json``'s dict. ``out``: the trajectory (.npz), ``plot``: plots (.png)."""
    from gridswarm.plant.model import Model
    from gridswarm.plant.simulate import simulate as integrate

    sc = load_scenario(scenario)
    system = sc.needs_system()
    duration = duration if duration is not None else sc.run.duration
    step = step if step is not None else sc.run.step
    _warn_operating_point(system, required=True)
    model = Model(system)
    x0 = model.initial_state()
    # deviation from the power flow's steady state (a rigid rotation if it runs below 1 pu)
    f0 = float(np.max(np.abs(model.rhs(0.0, x0) - model.rest_derivative(x0))))
    events = [e for e in sc.events if e.t <= duration]
    with Progress(f"simulate {sc.name}", duration, "sim s", decimals=2) as bar:
        traj = integrate(
            model, duration, step, solver or sc.run.solver, events, sc.run.record_every, x0, progress=bar.set
        )
    files = []
    try:
        if out:
            files.append(str(traj.save(out)))
        if plot:
            files.append(str(traj.plot(plot)))
    except OSError as exc:
        raise InputError(f"cannot write {exc.filename}: {exc.strerror}") from None
    final = {
        label: {name: float(y[-1]) for name, y in dict(traj.series(g, sfx)).items()}
        for label, g, sfx in (
            ("freq_pu", "freq", "freq"),
            ("p_pu", "p_f", "p"),
            ("q_pu", "q_f", "q"),
            ("v_pu", "v", "v"),
        )
    }
    if "dc.v" in traj.outputs:
        final["dc_v_pu"] = traj.outputs["dc.v"][-1].tolist()
    return dict(
        scenario=sc.name,
        states=model.n,
        duration_s=duration,
        wall_s=traj.meta["wall_s"],
        rtf=traj.meta["rtf"],
        solver=traj.meta["solver"],
        step_s=step,
        max_abs_initial_derivative=f0,
        final=final,
        files=files,
    )


def dispatch(scenario: str | Path | Scenario, delays: list[float] | None = None, plot: Path | None = None) -> dict:
    """The economic dispatch offline (Table 5.3): ``gridswarm dispatch --json``'s dict. ``delays``:
    link delays [s] (default: the scenario's); ``plot``: a folder for PNG plots."""
    from gridswarm.app import dispatch as ed

    return ed.run(load_scenario(scenario), delays, plot_dir=plot)


@dataclass
class RunResult:
    """One run: ``summary`` is its summary.json, ``folder`` its run folder (None: a reference run
    without ``out``), ``mcap`` its recording (None for a reference run)."""

    scenario: Scenario
    summary: dict
    folder: Path | None = None
    mcap: Path | None = None
    _periods: list | None = field(default=None, repr=False)  # a reference run's measurements, per period
    _launcher: object = field(default=None, repr=False)

    @property
    def ok(self) -> bool:
        """The run completed (was not cut short by an error or a stop)."""
        return bool(self.summary.get("completed")) and not self.summary.get("interrupted")

    def measurements(self):
        """Every converter's measurements of every control period as a long pandas DataFrame:
        columns ``t_s`` (sim time), ``dg``, then one per measured quantity, the unit in its name
        (``freq_pu``, ``v_pu``, ``p_f_pu``, ``q_f_pu``, ``v_pcc_pu``, ``theta_pcc_rad``,
        ``theta_o_rad``, the set points in force ``w_star_pu``, ``e_star_pu``; ``in_service``,
        ``pcc_closed``); rows by time, then in the scenario's order of converters."""
        import pandas as pd

        if self._periods is not None:
            meas = [m for period in self._periods for m in period]
        elif self.mcap is not None:
            meas = list(_recorded_meas(self.mcap))
        else:
            raise InputError("this run kept no measurements")
        rows = [msgspec.structs.asdict(m) for m in meas]
        order = {dg: i for i, dg in enumerate(self.scenario.needs_swarm().agents)}
        rows.sort(key=lambda d: (d["seq"], order.get(d["dg"], len(order)), d["dg"]))
        cols = {"t_s": [d["t"] for d in rows], "dg": [d["dg"] for d in rows]}
        cols.update({col: [d.get(f) for d in rows] for f, col in MEASURED.items()})
        return pd.DataFrame(cols)

    def hold_view(self) -> None:
        """``view="web"`` with ``view_hold``: keep the live view's viewer up until Ctrl-C."""
        if self._launcher is not None:
            self._launcher.hold_view()


def run(
    scenario: str | Path | Scenario,
    mode: str | None = None,
    duration: float | None = None,
    out: Path | None = None,
    *,
    seed: int = 0,
    scale: float | None = None,
    force: bool = False,
    progress: bool = False,
    deployment: Path | None = None,
    agents_per_process: int | None = None,
    view: str | None = None,
    web_port: int = 0,
    view_hold: bool = False,
) -> RunResult:
    """One run of the swarm: ``mode`` "lockstep" or "realtime" launches the processes (``gridswarm
    run``; default the scenario's [plant] mode), "reference" runs every law in this process
    (``gridswarm run --reference``, the lockstep result without middleware). ``duration`` [s]
    defaults to the scenario's; ``out`` is the run folder (default: a new runs/<run> for a launched
    run, none for a reference run); ``seed`` seeds the link emulator. The other keywords are those
    of ``gridswarm run``."""
    sc = load_scenario(scenario)
    if mode is not None and mode not in MODES:
        raise InputError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if mode == "reference":
        if view:
            raise InputError("--view watches the processes of a run; --reference has none")
        from gridswarm.app.reference import reference_result

        summary, ref = reference_result(sc, seed, out, duration, force, progress=progress)
        folder = Path(out) if out else None
        return RunResult(sc, summary, folder, None, _periods=ref.meas)
    from gridswarm.app.launcher import Launcher

    if sc.blackstart is None:  # a black start begins dark on purpose: every load unserved
        _warn_operating_point(sc.needs_system(), required=True)
    launcher = Launcher(
        sc,
        mode,
        scale,
        seed,
        out,
        duration,
        progress=progress,
        force=force,
        deployment=deployment,
        agents_per_process=agents_per_process,
        view=view,
        web_port=web_port,
        view_hold=view_hold,
    )
    try:
        summary = launcher.run()
    except BaseException:
        launcher.hold_view()
        raise
    mcap = launcher.folder / "run.mcap"
    return RunResult(sc, summary, launcher.folder, mcap if mcap.exists() else None, _launcher=launcher)


def _recorded_meas(mcap: Path):
    """The plant's measurements in a run's MCAP (anything else on their keys left out)."""
    from gridswarm.bridge import messages as M
    from gridswarm.bridge.recorder import read_messages

    for topic, _, _, d in read_messages(mcap):
        if "/plant/meas/" in topic:
            try:
                yield msgspec.convert(d, M.Meas)
            except msgspec.ValidationError:
                continue


def sweep(scenario: str | Path | Scenario, sets: dict | None = None, **kw):
    """A family of runs on Dask: ``gridswarm sweep`` (gridswarm/app/sweep.py, ``sweep.sweep``)."""
    from gridswarm.app import sweep as sw

    return sw.sweep(load_scenario(scenario), sets or {}, **kw)
