"""Which links each message travels: every layer has its own communication graph (the secondary's
[secondary] graph, the dispatch's [dispatch] graph, the incremental secondary's), and a message
goes to the out-neighbours of its sender in the graph of its layer. The re-synchronisation adds
three links of its own: the PCC measurement unit to the sync leader (delay ``[sync] pcc_delay_s``),
and the leader to the DSO and back (the [links] default). The bridge and the in-process reference
route with this one table; the link emulator carries the union (a link shared by two layers is
one link: one delay, one loss process, one cut)."""

from __future__ import annotations

import dataclasses

from gridswarm.agents.graph import CommGraph
from gridswarm.bridge import messages as M

from gridswarm.scenario import LinkParams, Scenario

PCC = "PCC"  # the PCC measurement unit at the grid breaker, a link endpoint
DSO = "dso"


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
        self.sync_leader = sc.sync.leader if sc.sync is not None else None
        if self.sync_leader is not None:
            lead = self.sync_leader
            self._dst.update({(M.Pcc, PCC): [lead], (M.CloseRequest, lead): [DSO], (M.CloseReply, DSO): [lead]})
            self._extra = [(PCC, lead), (lead, DSO), (DSO, lead)]
            pcc = LinkParams(delay_s=sc.sync.pcc_delay_s)
            self.links = dataclasses.replace(self.links, edges={**self.links.edges, (PCC, lead): pcc})

    @property
    def has_dso(self) -> bool:
        """The run has a DSO process (it answers the sync leader's close requests)."""
        return self.sync_leader is not None

    def edges(self) -> list[tuple[str, str]]:
        """Every directed link of any layer, in a fixed order (the secondary's first)."""
        out: list[tuple[str, str]] = []
        for g in self.graphs.values():
            out += [(s, d) for s, d, _ in g.edges if (s, d) not in out]
        return out + [e for e in self._extra if e not in out]

    def destinations(self, src: str, msg) -> list[str]:
        """The out-neighbours of ``src`` that ``msg`` goes to."""
        return self._dst.get((type(msg), src), [])
