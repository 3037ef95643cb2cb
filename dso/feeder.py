"""The switch topology of a feeder after a blackout, and which buses a source energises through
it (thesis Chapter 6).

The DSO reasons on it (which DG PCCs closed branches join to the leader's bus, ``dso.plan``) and
the offline harness (``gridswarm.app.blackstart_harness``) uses the same reachability as its
energisation model, the plant's job in a plant run. Bus IDs are the case's external numbers; loads
in kW and kVAr, for reports. Layer 1: no middleware, no process.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping


class Feeder:
    """The switch topology of a feeder: buses (external IDs), branches (from, to, name "a-b") with
    their default state, each DG's PCC bus, and optional bus loads [kW, kVAr] for reports.

    :meth:`live` is the energisation model of the offline harness (the plant's job in a plant run): a
    bus is live when a path of closed branches joins it to the PCC of a source (a running converter
    with its contactor closed). The DSO uses the same reachability on its own topology."""

    def __init__(
        self,
        bus_ids: Iterable[int],
        branches: Iterable[tuple[int, int, str]],
        closed: Mapping[str, bool],
        dg_bus: Mapping[int, int],
        loads_kw: Mapping[int, tuple[float, float]] | None = None,
    ):
        self.bus_ids = tuple(int(b) for b in bus_ids)
        self.branches = tuple((int(a), int(b), str(n)) for a, b, n in branches)
        self.closed = {n: bool(closed.get(n, True)) for _, _, n in self.branches}
        self.dg_bus = {int(k): int(v) for k, v in dg_bus.items()}
        self.loads_kw = dict(loads_kw or {})
        self.names = {n for _, _, n in self.branches}
        self._adj: dict[int, list[tuple[int, str]]] = {b: [] for b in self.bus_ids}
        for a, b, n in self.branches:
            self._adj[a].append((b, n))
            self._adj[b].append((a, n))
        self._memo: dict = {}

    @classmethod
    def from_system(cls, system, open_switches: Iterable[str] = ()) -> Feeder:
        """From a :class:`gridswarm.plant.system.System`: ``net.br_from``/``br_to`` (indices into
        ``bus_ids``), ``br_names`` ("10-11"), ``br_closed``; DG k = the k-th converter of ``gfr``;
        ``open_switches`` are open whatever the case says (the state after the blackout)."""
        net = system.net
        ids = [int(b) for b in net.bus_ids]
        names = list(net.br_names) or [f"{ids[a]}-{ids[b]}" for a, b in zip(net.br_from, net.br_to)]
        shut = set(open_switches)
        unknown = shut - set(names)
        if unknown:
            raise KeyError(f"no such line switch: {', '.join(sorted(unknown))}")
        closed = {n: bool(c) and n not in shut for n, c in zip(names, net.br_closed)}
        dg_bus = {k + 1: ids[int(b)] for k, b in enumerate(system.gfr.bus)} if system.gfr is not None else {}
        loads: dict[int, tuple[float, float]] = {}
        if system.loads is not None:
            s_kw = system.bases.s_va / 1e3
            for b, p, q in zip(system.loads.bus, system.loads.p, system.loads.q):
                old = loads.get(ids[int(b)], (0.0, 0.0))
                loads[ids[int(b)]] = (old[0] + float(p) * s_kw, old[1] + float(q) * s_kw)
        return cls(ids, [(ids[a], ids[b], n) for a, b, n in zip(net.br_from, net.br_to, names)], closed, dg_bus, loads)

    def live(self, closed: Mapping[str, bool], sources: Iterable[int]) -> frozenset[int]:
        """Buses joined to a source bus by closed branches (``closed`` overrides the defaults)."""
        key = (tuple(sorted((n, bool(v)) for n, v in closed.items())), tuple(sorted(set(sources))))
        hit = self._memo.get(key)
        if hit is not None:
            return hit
        state = {**self.closed, **closed}
        seen = set(key[1])
        todo = list(seen)
        while todo:
            b = todo.pop()
            for nb, n in self._adj.get(b, ()):
                if nb not in seen and state.get(n, True):
                    seen.add(nb)
                    todo.append(nb)
        out = frozenset(seen)
        if len(self._memo) > 256:
            self._memo.clear()
        self._memo[key] = out
        return out

    def load_kw(self, buses: Iterable[int]) -> tuple[float, float]:
        """Nominal P [kW], Q [kVAr] of the loads at ``buses``."""
        p = q = 0.0
        for b in buses:
            lp, lq = self.loads_kw.get(b, (0.0, 0.0))
            p, q = p + lp, q + lq
        return p, q
