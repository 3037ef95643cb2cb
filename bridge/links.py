"""Link emulator: per directed link delay, jitter, loss and cut, in any clock, with no I/O.

Used by the bridge process (lockstep: sim time; realtime: wall time scaled to sim seconds) and,
unchanged, by the in-process reference. Times are seconds of whatever clock the caller passes.

Model, per directed edge (src, dst) of the communication graph:

* ``t_due = t_sent + delay_s + jitter_s * u``, with ``u ~ Uniform[0, 1)``: jitter only adds delay,
  uniformly in [0, jitter_s). Jitter can reorder messages on a link, as a datagram network does.
* a message is lost when ``v < loss`` with ``v ~ Uniform[0, 1)``; a cut link drops every message.
* each edge has its own RNG, ``numpy`` PCG64 seeded from ``SeedSequence([seed, edge index])``, and
  every message sent on it draws exactly two numbers (u, v), also when the link is cut or lossless.
  So the k-th message on a link meets the same fate whatever other links do, and whatever order
  the caller sends in across links.
* changes (``set``, ``cut``, ``restore``) apply to messages sent afterwards; messages already in
  flight keep their due time and are delivered.

``due(t)`` releases messages in the order (t_due, edge index, send order), so the result is
deterministic. In lockstep the bridge calls ``due(t_k)`` at each period start, so a message is
used at the first period start t_m >= t_sent + delay (a zero-delay link still costs one period).
``due(t, up)`` also drops (and counts as dropped) the messages due on a link that ``up(src, dst)``
says is down at delivery: a black start's link between two DGs works only while both ends are
powered (Section 6.3).
"""

from __future__ import annotations

import heapq
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from gridswarm.bridge.messages import MAX_DELAY_S, LinkCommand, LinkState
from gridswarm.scenario import Links

EPS = 1e-12  # [s] tolerance on t_due <= t, absorbs round-off of k * T_s + delay


class Due(NamedTuple):
    """A message leaving a link: ``t_due`` is when it was due (same clock as ``t_sent``)."""

    src: str
    dst: str
    t_sent: float
    t_due: float
    msg: Any


@dataclass
class _Link:
    src: str
    dst: str
    delay_s: float
    jitter_s: float
    loss: float
    cut: bool
    rng: np.random.Generator
    sent: int = 0
    delivered: int = 0
    dropped: int = 0


def _check(delay_s, jitter_s, loss):
    if delay_s is not None and not 0 <= delay_s <= MAX_DELAY_S:
        raise ValueError(f"delay_s must be in [0, {MAX_DELAY_S:g}] s, got {delay_s!r}")
    if jitter_s is not None and not 0 <= jitter_s <= MAX_DELAY_S:
        raise ValueError(f"jitter_s must be in [0, {MAX_DELAY_S:g}] s, got {jitter_s!r}")
    if loss is not None and not 0 <= loss <= 1:
        raise ValueError(f"loss must be a probability in [0, 1], got {loss!r}")


class LinkEmulator:
    """Emulates the directed links ``edges`` ((src, dst) or (src, dst, weight) tuples, order kept)
    with the impairments of ``links``; ``seed`` makes losses and jitter reproducible."""

    def __init__(self, links: Links, edges: Iterable, seed: int):
        self._links: dict[tuple[str, str], _Link] = {}
        for e in edges:
            src, dst = e[0], e[1]
            if (src, dst) in self._links:
                continue
            p = links.params(src, dst)
            rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, len(self._links)])))
            self._links[(src, dst)] = _Link(src, dst, p.delay_s, p.jitter_s, p.loss, p.cut, rng)
        self._order = list(self._links.values())  # edge index -> link
        self._index = {e: i for i, e in enumerate(self._links)}
        self._out: dict[str, list[_Link]] = {}
        for link in self._links.values():
            self._out.setdefault(link.src, []).append(link)
        self._heap: list = []
        self._count = 0  # send order, the last tie-break

    @property
    def edges(self) -> list[tuple[str, str]]:
        return list(self._links)

    def send(self, src: str, t_sent: float, msg, dsts=None) -> None:
        """Queue one copy of ``msg`` on the links from ``src`` to each of ``dsts`` (default: every
        out-link of ``src``), sent at ``t_sent``."""
        links = self._out.get(src, ()) if dsts is None else [self._links[src, d] for d in dsts]
        for link in links:
            u, v = link.rng.random(2)
            link.sent += 1
            if link.cut or v < link.loss:
                link.dropped += 1
                continue
            t_due = t_sent + link.delay_s + link.jitter_s * u
            heapq.heappush(self._heap, (t_due, self._index[link.src, link.dst], self._count, t_sent, msg))
            self._count += 1

    def due(self, t: float, up: Callable[[str, str], bool] | None = None) -> list[Due]:
        """Pop every queued message with t_due <= t (+1e-12), in (t_due, edge, send) order; with
        ``up``, those on a link that is down now are dropped instead."""
        out = []
        while self._heap and self._heap[0][0] <= t + EPS:
            t_due, i, _, t_sent, msg = heapq.heappop(self._heap)
            link = self._order[i]
            if up is not None and not up(link.src, link.dst):
                link.dropped += 1
                continue
            link.delivered += 1
            out.append(Due(link.src, link.dst, t_sent, t_due, msg))
        return out

    def next_due(self) -> float | None:
        """Due time of the earliest queued message, None when nothing is in flight."""
        return self._heap[0][0] if self._heap else None

    def _select(self, edges) -> list[_Link]:
        """The links named by ``edges`` ([src, dst] pairs); empty or None means all links."""
        if not edges:
            return list(self._links.values())
        out = []
        for e in edges:
            key = (e[0], e[1])
            if key not in self._links:
                known = ", ".join(f"{s}->{d}" for s, d in self._links)
                raise ValueError(f"{e[0]}->{e[1]} is not a link of the communication graph (links: {known})")
            out.append(self._links[key])
        return out

    def set(
        self, edges, delay_s: float | None = None, jitter_s: float | None = None, loss: float | None = None
    ) -> None:
        """Change delay [s], jitter [s] and/or loss probability of ``edges`` (all if empty)."""
        _check(delay_s, jitter_s, loss)
        for link in self._select(edges):
            link.delay_s = link.delay_s if delay_s is None else float(delay_s)
            link.jitter_s = link.jitter_s if jitter_s is None else float(jitter_s)
            link.loss = link.loss if loss is None else float(loss)

    def cut(self, edges) -> None:
        """Cut ``edges`` (all if empty): later messages on them are dropped."""
        for link in self._select(edges):
            link.cut = True

    def restore(self, edges) -> None:
        """Undo a cut on ``edges`` (all if empty)."""
        for link in self._select(edges):
            link.cut = False

    def state(self) -> list[LinkState]:
        """Parameters and counters of every link, in edge order."""
        return [
            LinkState(k.src, k.dst, k.delay_s, k.jitter_s, k.loss, k.cut, k.sent, k.delivered, k.dropped)
            for k in self._order
        ]

    def command(self, cmd: LinkCommand) -> str:
        """Carry out a LinkCommand (op set, cut, restore or show); returns a one-line account.
        Listed edges that are not links of the graph are skipped and named; raises ValueError naming
        the field at fault when nothing is left to act on or the command is malformed."""
        if cmd.op == "show":
            return f"{len(self.edges)} links"
        if cmd.op not in ("set", "cut", "restore"):
            raise ValueError(f"op must be one of set, cut, restore, show; got {cmd.op!r}")
        for i, e in enumerate(cmd.edges):
            if len(e) != 2:
                raise ValueError(f"edges[{i}] must be [src, dst], got {e!r}")
        edges = [e for e in cmd.edges if tuple(e) in self._links]
        skipped = [f"{s}->{d}" for s, d in cmd.edges if (s, d) not in self._links]
        if cmd.edges and not edges:
            raise ValueError(
                f"edges: none of {', '.join(skipped)} is a link of the communication graph "
                f"(links: {', '.join(f'{s}->{d}' for s, d in self.edges)})"
            )
        if cmd.op == "set":
            if cmd.delay_s is None and cmd.jitter_s is None and cmd.loss is None:
                raise ValueError("op 'set' needs at least one of delay_s, jitter_s, loss")
            self.set(edges, cmd.delay_s, cmd.jitter_s, cmd.loss)
            what = ", ".join(
                f"{f} = {v:g}"
                for f, v in (("delay_s", cmd.delay_s), ("jitter_s", cmd.jitter_s), ("loss", cmd.loss))
                if v is not None
            )
        else:
            getattr(self, cmd.op)(edges)
            what = cmd.op
        names = ", ".join(f"{s}->{d}" for s, d in edges) or "all links"
        return f"{names}: {what}" + (f" (skipped, not links: {', '.join(skipped)})" if skipped else "")
