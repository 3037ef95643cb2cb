"""The in-process reference run: plant, agents and links in one process, no middleware.

It calls the very objects the processes use (``PlantCore``, ``SecondaryAgent``, ``LinkEmulator``)
in the lockstep order of README.md: period k = measurements, deliveries due by t_k, every agent's
step, its message onto the links, the set points checked and applied, integration to t_{k+1}.
Lockstep over Zenoh must reproduce it to round-off (JSON floats round-trip exactly), which is the
test that the middleware path is faithful. Faults that happen at wall-clock moments in a process
run (an agent killed, a breaker operated by query) enter as the periods at which the run recorded
them (``Outage``, ``operations``), so a faulted lockstep run can be reproduced too.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from gridswarm.agents.secondary import SecondaryAgent
from gridswarm.bridge import messages as M
from gridswarm.scenario.swarm import RunConfig
from gridswarm.bridge.links import LinkEmulator
from gridswarm.plant.process import PlantCore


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
    setpoints: list[dict[str, M.SetPoint]] = field(default_factory=list)
    deliveries: list[list[M.Delivery]] = field(default_factory=list)
    links: list[M.LinkState] = field(default_factory=list)
    sent: dict[str, int] = field(default_factory=dict)


def run_reference(cfg: RunConfig, duration: float, seed: int = 0, outages: dict[str, Outage] | None = None,
                  operations: list[tuple[int, str, str, dict]] = ()) -> ReferenceRun:
    """Run ``duration`` [s] in lockstep order; ``outages`` by agent name, ``operations`` (period,
    kind, target, params) applied to the plant during that period (as the plant applies a breaker
    query between receiving set points and integrating)."""
    outages = outages or {}
    core = PlantCore(cfg)
    agents = {dg: SecondaryAgent.from_config(cfg, dg) for dg in cfg.agents}
    emu = LinkEmulator(cfg.links, cfg.secondary.edges, seed)
    out = ReferenceRun()
    pending = list(cfg.links.events)
    for _ in range(int(round(duration / cfg.plant.period_s))):
        while pending and pending[0][0] <= core.t + 1e-12:  # the bridge applies them on Clock(k)
            emu.command(pending.pop(0)[1])
        meas = core.measurements()
        due = [M.Delivery(d.src, d.dst, core.k, d.t_sent, core.t, d.msg) for d in emu.due(core.t)]
        sps = {}
        for m in meas:
            gone = outages.get(m.dg)
            if gone is not None and core.k > gone.last_step:
                continue
            agent = agents[m.dg]
            for j in agent.a:
                if j in outages and core.k >= outages[j].noticed:
                    agent.drop_neighbour(j)
            sp, msg = agent.step(m, [d for d in due if d.dst == m.dg])
            if msg is not None:
                emu.send(m.dg, m.t, msg)
            if gone is not None and core.k > gone.last_setpoint:
                continue
            if core.check(m.dg, sp, lockstep=True) is None:
                sps[m.dg] = sp
            else:
                core.rejected += 1
        for k, kind, target, params in operations:
            if k == core.k:
                core.apply(kind, target, params)
        out.meas.append(meas)
        out.setpoints.append(sps)
        out.deliveries.append(due)
        core.apply_setpoints(sps)
        core.advance()
    out.links = emu.state()
    out.sent = {dg: a.sent for dg, a in agents.items()}
    return out
