"""Which links each message travels: every layer has its own communication graph (the secondary's
[secondary] graph, the dispatch's [dispatch] graph, the incremental secondary's), and a message
goes to the out-neighbours of its sender in the graph of its layer. The bridge and the in-process
reference route with this one table; the link emulator carries the union of the graphs (a link
shared by two layers is one link: one delay, one loss process, one cut)."""

from __future__ import annotations

from gridswarm.agents.graph import CommGraph
from gridswarm.bridge import messages as M

from gridswarm.scenario import Scenario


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

    def edges(self) -> list[tuple[str, str]]:
        """Every directed link of any layer, in a fixed order (the secondary's first)."""
        out: list[tuple[str, str]] = []
        for g in self.graphs.values():
            out += [(s, d) for s, d, _ in g.edges if (s, d) not in out]
        return out

    def destinations(self, src: str, msg) -> list[str]:
        """The out-neighbours of ``src`` that ``msg`` goes to."""
        return self._dst.get((type(msg), src), [])
