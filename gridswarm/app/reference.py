"""The in-process reference run: plant, agents and links in one process, no middleware.

It calls the very objects the processes use (``PlantCore``, ``AgentCore``, ``LinkEmulator`` with
the bridge's ``Routes``, and the plant role's message builders) in the lockstep
order of docs/wire.md: period k = measurements, deliveries due by t_k, every agent's step, its
message onto the links, the set points checked (refusals counted, the previous set point kept)
and applied, integration to t_{k+1}. Lockstep over Zenoh must reproduce it to round-off (JSON
floats round-trip exactly), which is the test that the middleware path is faithful. Faults that
happen at wall-clock moments in a process run (an agent killed, a breaker operated by query)
enter as the periods at which the run recorded them (``Outage``, ``operations``), so a faulted
lockstep run can be reproduced too.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from gridswarm.agents.role import AgentCore
from gridswarm.app.health import HealthWatch, run_status
from gridswarm.app.launcher import run_folder
from gridswarm.app.progress import Progress
from gridswarm.app.summary import Observed, change_periods, settling, summary
from gridswarm.bridge import messages as M
from gridswarm.bridge.links import LinkEmulator
from gridswarm.bridge.routes import DSO, PCC, Routes
from gridswarm.dso.role import DsoCore
from gridswarm.errors import InputError
from gridswarm.plant.core import PlantCore
from gridswarm.plant.events import Action
from gridswarm.plant.role import BreakerService, black_start_state, command, meas_messages, pcc_message
from gridswarm.scenario import Scenario


@dataclass(frozen=True)
class Outage:
    """An agent that stops mid-run (a crash, kill -9), in control periods: it steps up to
    ``last_step``, the plant applies its set points up to ``last_setpoint`` (then holds the last
    one), and from period ``noticed`` on the bridge's ticks list it dead, so its out-neighbours
    leave it out of their sums."""

    last_step: int
    last_setpoint: int
    noticed: int


@dataclass
class ReferenceRun:
    meas: list[list[M.Meas]] = field(default_factory=list)  # per period, per converter
    setpoints: list[dict[str, M.SetPoint]] = field(default_factory=list)  # accepted, per period
    deliveries: list[list[M.Delivery]] = field(default_factory=list)
    links: list[M.LinkState] = field(default_factory=list)
    sent: dict[str, int] = field(default_factory=dict)
    refused: dict[str, int] = field(default_factory=dict)  # refused set points per converter
    status: list = field(default_factory=list)  # the agents' Dispatch/Sync/BlackStartStatus, the DsoStatus
    outs: list[list[M.AgentOut]] = field(default_factory=list)  # per period, what every agent and the DSO sent
    pcc: list[M.Pcc] = field(default_factory=list)  # the grid breaker's measurement, every period
    switches: list[tuple[float, dict[str, bool]]] = field(default_factory=list)  # black start: (t, state) on change
    refused_closes: int = 0


def run_reference(  # noqa: C901
    sc: Scenario,
    duration: float,
    seed: int = 0,
    outages: dict[str, Outage] | None = None,
    operations: list[tuple[int, Action]] = (),
    progress: bool | None = None,
) -> ReferenceRun:
    """Run ``duration`` [s] in lockstep order; ``outages`` by agent name, ``operations`` (period,
    event) applied to the plant during that period (as the plant applies a breaker
    query between receiving set points and integrating); ``progress``: that of
    gridswarm/app/progress.py (None: the command line's choice)."""
    swarm = sc.needs_swarm()
    outages = outages or {}
    core = PlantCore(sc.needs_system(), sc.events, sc.run.step, sc.run.solver, swarm.plant)
    agents = {dg: AgentCore(sc, dg) for dg in swarm.agents}
    routes = Routes(sc)
    emu = LinkEmulator(routes.links, routes.edges(), seed)
    dso = DsoCore(sc, session=0) if routes.has_dso else None
    sync = sc.sync.params if sc.sync is not None else None
    breakers = BreakerService(core, sync)
    out = ReferenceRun()
    scheduled = list(swarm.links.events)
    with Progress(f"reference {sc.name}", duration, "sim s", decimals=2, show=progress) as bar:
        for _ in range(int(round(duration / swarm.plant.period_s))):
            bar.set(core.t)
            while scheduled and scheduled[0].t <= core.t + 1e-12:  # the bridge applies them on Clock(k)
                emu.command(scheduled.pop(0))
            pcc = core.pcc() if sync is not None else None  # as the plant role publishes them
            meas = meas_messages(core.k, core.t, core.names, core.readings())
            listed = {dg for dg in swarm.agents if dg not in outages or core.k < outages[dg].noticed} | {DSO}
            grid = black_start_state(core, sc.blackstart)  # as the plant puts it in Clock(k)
            routes.power(grid.get("powered"), listed)
            if "switches" in grid and (not out.switches or out.switches[-1][1] != grid["switches"]):
                out.switches.append((core.t, grid["switches"]))
            due = [
                M.Delivery(d.src, d.dst, core.k, d.t_sent, core.t, d.msg)
                for d in emu.due(core.t, routes.link_up)
                if d.dst in listed
            ]
            if pcc is not None:  # the bridge queues it on Clock(k), after the release
                out.pcc.append(pcc_message(pcc))
                emu.send(PCC, core.t, out.pcc[-1], routes.destinations(PCC, out.pcc[-1]))
            accepted = {}
            outs = []
            for m in meas:
                gone = outages.get(m.dg)
                if gone is not None and core.k > gone.last_step:
                    continue
                agent = agents[m.dg]
                for j in agent.a:
                    if j in outages and core.k >= outages[j].noticed:
                        agent.drop_neighbour(j)
                up = tuple(sorted(routes.up.get(m.dg, ()))) if sc.blackstart is not None else None
                sent, sp, status = agent.step(m, [d for d in due if d.dst == m.dg], up)
                outs.append(sent)
                for msg in sent.msgs:
                    emu.send(m.dg, m.t, msg, routes.destinations(m.dg, msg))
                out.status += status
                if gone is not None and core.k > gone.last_setpoint:
                    continue
                if core.check(m.dg, command(sp), lockstep=True) is None:
                    accepted[m.dg] = sp
                else:
                    core.refuse(m.dg)
            if dso is not None:
                answers = dso.step(core.k, core.t, [d for d in due if d.dst == DSO], breakers, grid.get("switches"))
                outs.append(answers)
                if dso.status is not None:
                    out.status.append(dso.status)
                for msg in answers.msgs:
                    emu.send(DSO, core.t, msg, routes.destinations(DSO, msg))
            for k, ev in operations:
                if k == core.k:
                    core.operate(ev)
            out.meas.append(meas)
            out.setpoints.append(accepted)
            out.deliveries.append(due)
            out.outs.append(outs)
            core.apply_setpoints([command(sp) for sp in accepted.values()])
            core.advance()
    out.links = emu.state()
    out.sent = {dg: a.law.sent for dg, a in agents.items()}
    out.refused = dict(core.refused)
    out.refused_closes = dso.refused if dso is not None else 0
    return out


def reference_summary(sc: Scenario, seed: int = 0, out: Path | None = None, duration: float | None = None) -> dict:
    """The in-process reference with the same summary as a launched run (``gridswarm run
    --reference``): the lockstep result without processes or middleware, for batch studies (no
    MCAP; summary.json and scenario.toml in ``out`` if given)."""
    return reference_result(sc, seed, out, duration)[0]


def reference_result(
    sc: Scenario,
    seed: int = 0,
    out: Path | None = None,
    duration: float | None = None,
    force: bool = False,
    progress: bool | None = None,
) -> tuple[dict, ReferenceRun]:
    """``reference_summary`` and the run itself (every period's measurements); ``force`` replaces
    an earlier run in ``out``; ``progress`` as :func:`run_reference`'s."""
    duration = duration if duration is not None else sc.run.duration
    if not duration > 0:
        raise InputError(f"--duration must be > 0 s, got {duration!r}")
    folder = run_folder(out, Path(out).name, force) if out else None
    t0 = time.monotonic()
    ref = run_reference(sc, duration, seed, progress=progress)
    names = sc.needs_swarm().agents
    watch = HealthWatch.of(sc)
    for ms in ref.meas:  # every measurement, as the launcher sees them
        for m in ms:
            watch.see(m)
    seen = Observed(
        t=duration,
        refused=sum(ref.refused.values()),
        refused_by_dg=ref.refused,
        meas={m.dg: m for m in ref.meas[-1]},
        links=ref.links,
        dispatch=[s for s in ref.status if isinstance(s, M.DispatchStatus)],
        sync=[s for s in ref.status if isinstance(s, M.SyncStatus)],
        blackstart=[s for s in ref.status if isinstance(s, M.BlackStartStatus)],
        dso=[s for s in ref.status if isinstance(s, M.DsoStatus)],
        trace={dg: [ms[i] for ms in ref.meas] for i, dg in enumerate(names)} if sc.blackstart is not None else {},
        outs=[o for outs in ref.outs for o in outs if o.msgs],
        switches=ref.switches,
        pcc=ref.pcc,
        series={dg: [(ms[i].t, ms[i].p_f, ms[i].q_f, ms[i].freq) for ms in ref.meas] for i, dg in enumerate(names)},
        refused_closes=ref.refused_closes,
        health=watch,
        before_change={
            k: {m.dg: m for m in ref.meas[k]} for k in (change_periods(sc) if sc.dispatch else ()) if k < len(ref.meas)
        },
    )
    files = [str(folder / "summary.json"), str(folder / "scenario.toml")] if folder else []
    result = summary(sc, seen, "reference", seed, time.monotonic() - t0, files)
    result.update(
        **({"run": folder.name} if folder else {}),
        completed=True,
        interrupted=False,
        ended_by="completed",
        status=run_status(True, False, result["health"]["verdict"]),
        messages_sent=ref.sent,
        refused_by_dg=ref.refused,
        settling=settling(sc, ref.meas),
    )
    if folder:
        (folder / "summary.json").write_text(json.dumps(result, indent=1))
        (folder / "scenario.toml").write_text(sc.to_toml())
    return result, ref
