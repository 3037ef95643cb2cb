"""Which links each message travels: every layer has its own communication graph (the secondary's
[secondary] graph, the dispatch's [dispatch] graph, the incremental secondary's), and a message
goes to the out-neighbours of its sender in the graph of its layer. The re-synchronisation adds
four links of its own: the PCC measurement unit to the sync leader and to the DSO (delay ``[sync]
pcc_delay_s``; the DSO judges a close request on its own reading, not on the leader's), and the
leader to the DSO and back (the [links] default). The bridge and the in-process reference
route with this one table; the link emulator carries the union (a link shared by two layers is
one link: one delay, one loss process, one cut).

A black start (Chapter 6) routes its DG-to-DG messages over the available communication graph
([blackstart] graph, both ways, [blackstart] delay_s unless [[links.edge]] says otherwise) by the
agent IDs they carry: destination 0 is every neighbour whose link is up, any other the DG of that
ID. A link between two DGs is up while both are in the run and powered (Section 6.3: the leader
always, a follower while its PCC is above v_powered_pu); ``power`` sets that state from the plant's
report every period, and a message due on a link that is down is lost. The leader and the DSO
talk over a link of their own ([blackstart] dso_delay_s), always up.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

from gridswarm.agents.graph import CommGraph
from gridswarm.bridge import messages as M
from gridswarm.scenario import LinkParams, Scenario

PCC = "PCC"  # the PCC measurement unit at the grid breaker, a link endpoint
DSO = "dso"
PER_KIND = 4  # messages of one kind to one destination an AgentOut may carry (the laws send one)


class Routes:
    def __init__(self, sc: Scenario):
        swarm = sc.needs_swarm()
        self.graphs: dict[type, CommGraph] = {M.Consensus: swarm.graph}
        d = sc.dispatch
        if d is not None:
            self.graphs[M.Dispatch] = d.graph
            if d.incremental is not None:
                self.graphs[M.Incremental] = d.incremental.graph
        self._dst: dict[tuple[type, str], list[str]] = {
            (kind, src): g.out_neighbours(src) for kind, g in self.graphs.items() for src in swarm.agents
        }
        self._extra: list[tuple[str, str]] = []
        self.links = swarm.links
        extra_params: dict[tuple[str, str], LinkParams] = {}
        self.sync_leader = sc.sync.leader if sc.sync is not None else None
        if self.sync_leader is not None:
            lead = self.sync_leader
            self._dst.update({(M.Pcc, PCC): [lead, DSO], (M.CloseRequest, lead): [DSO], (M.CloseReply, DSO): [lead]})
            self._extra = [(PCC, lead), (PCC, DSO), (lead, DSO), (DSO, lead)]
            extra_params[PCC, lead] = extra_params[PCC, DSO] = LinkParams(delay_s=sc.sync.pcc_delay_s)
        bs = sc.blackstart
        self.blackstart = bs
        self.available: dict[str, tuple[str, ...]] = {}  # black start: each DG's neighbours (both ways)
        self.up: dict[str, frozenset[str]] = {}  # black start: each DG's neighbours whose link is up now
        self.names: tuple[str, ...] = ()  # black start: agent ID k is names[k - 1]
        if bs is not None:
            self.names = bs.agents
            nbrs: dict[str, set[str]] = {a: set() for a in bs.agents}
            for a, b in bs.links:
                nbrs[a].add(b)
                nbrs[b].add(a)
            self.available = {a: tuple(sorted(n)) for a, n in nbrs.items()}
            hop = dataclasses.replace(self.links.default, delay_s=bs.delay_s)
            for a, ns in self.available.items():
                for b in ns:
                    self._extra.append((a, b))
                    extra_params[a, b] = self.links.edges.get((a, b), hop)
            lead = bs.leader
            self._dst.update({(kind, lead): [DSO] for kind in (M.ConnectRequest, M.Ready)})
            self._dst.update(
                {(kind, DSO): [lead] for kind in (M.BlackStart, M.ConnectGrant, M.ConnectDeny, M.StepDone)}
            )
            self._extra += [(lead, DSO), (DSO, lead)]
            extra_params[lead, DSO] = extra_params[DSO, lead] = dataclasses.replace(
                self.links.default, delay_s=bs.dso_delay_s
            )
            self.power(None, set(bs.agents))
        if extra_params:
            self.links = dataclasses.replace(self.links, edges={**self.links.edges, **extra_params})

    @property
    def has_dso(self) -> bool:
        """The run has a DSO process (the sync leader's close requests, the black start's plan)."""
        return self.sync_leader is not None or self.blackstart is not None

    def edges(self) -> list[tuple[str, str]]:
        """Every directed link of any layer, in a fixed order (the secondary's first)."""
        out: list[tuple[str, str]] = []
        for g in self.graphs.values():
            out += [(s, d) for s, d, _ in g.edges if (s, d) not in out]
        return out + [e for e in dict.fromkeys(self._extra) if e not in out]

    def power(self, powered: Iterable[str] | None, live: Iterable[str]) -> None:
        """Black start: the link-up state from the converters the plant reports powered (None: all)
        and the agents in the run; the leader counts as powered (its own supply, Section 6.3)."""
        bs = self.blackstart
        if bs is None:
            return
        live = set(live)
        on = (set(bs.agents) if powered is None else set(powered) | {bs.leader}) & live
        self.up = {
            a: frozenset(b for b in ns if b in on) if a in on else frozenset() for a, ns in self.available.items()
        }

    def max_msgs(self, src: str) -> int:
        """The most messages one ``AgentOut`` of ``src`` may carry, from its graphs: ``PER_KIND`` for
        each message kind it sends (each goes to all its out-neighbours of that layer at once) and,
        in a black start, for each DG message kind to each available neighbour and to all."""
        kinds = sum(1 for _, s in self._dst if s == src)
        if src in self.available:
            kinds += len(M.DG_MESSAGES) * (len(self.available[src]) + 1)
        return PER_KIND * max(kinds, 1)

    def link_up(self, src: str, dst: str) -> bool:
        """Whether a message from ``src`` can reach ``dst`` now (only DG-DG links of a black start go down)."""
        if dst not in self.available.get(src, ()):
            return True
        return dst in self.up[src]

    def destinations(self, src: str, msg) -> list[str]:
        """The out-neighbours of ``src`` that ``msg`` goes to."""
        if isinstance(msg, M.DG_MESSAGES):
            if msg.dst == M.BROADCAST:
                return sorted(self.up.get(src, ()))
            dst = self.names[msg.dst - 1] if 1 <= msg.dst <= len(self.names) else None
            return [dst] if dst in self.available.get(src, ()) else []
        return self._dst.get((type(msg), src), [])


def ticks_ahead(sc) -> bool:
    """Lockstep: whether the bridge ticks period k + 1 as soon as every AgentOut of period k is in,
    without waiting for the plant's Clock(k + 1). It may whenever a Tick carries nothing of the
    plant's state: its deliveries are those sent up to period k, its time is (k + 1) T_s. Not with a
    DSO (a synchronisation's PCC reading, a black start's powered converters and switches are in
    the Clock of the period). The plant then lets the bridge close a period one period late."""
    return sc.sync is None and sc.blackstart is None
