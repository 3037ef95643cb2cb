"""Communication-graph utilities (thesis Section 2.6, eqs. (2.52)-(2.63)).

Orientation: ``A[i, j] = a_ij`` is the weight of the link **from j to i**, i.e. a_ij > 0 means
agent i receives from agent j (the convention of (2.52)). Row i holds i's in-neighbours; column j
the agents that receive from j. No self-loops. Nodes are indices 0..N-1 in the order of ``names``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def adjacency(edges, names) -> np.ndarray:
    """A from ``(src, dst, a)`` triples (information flows src -> dst): A[dst, src] = a."""
    idx = {n: k for k, n in enumerate(names)}
    A = np.zeros((len(names), len(names)))
    for src, dst, a in edges:
        if src == dst:
            raise ValueError(f"self-loop on {src!r}")
        A[idx[dst], idx[src]] = a
    return A


def in_degree(A) -> np.ndarray:
    """d_i = sum_j a_ij (2.52): row sums."""
    return np.asarray(A, float).sum(axis=1)


def out_degree(A) -> np.ndarray:
    """sum_i a_ij: column sums (used only by the bound (2.77))."""
    return np.asarray(A, float).sum(axis=0)


def laplacian(A) -> np.ndarray:
    """L = D - A (2.53)-(2.54); L 1 = 0."""
    A = np.asarray(A, float)
    return np.diag(in_degree(A)) - A


def pinned_laplacian(A, g) -> np.ndarray:
    """L + G with G = diag(g) (2.63): the matrix of the cooperative tracker (2.61)."""
    return laplacian(A) + np.diag(np.asarray(g, float))


def in_neighbours(A, i: int) -> list[int]:
    """N_i = {j : a_ij > 0}: the agents i receives from."""
    return [int(j) for j in np.flatnonzero(np.asarray(A)[i] > 0)]


def reachable_from(A, root) -> set[int]:
    """Nodes reachable from ``root`` (an index or an iterable of indices) along directed edges
    j -> i (a_ij > 0), the roots included."""
    A = np.asarray(A)
    seen = {root} if isinstance(root, (int, np.integer)) else set(root)
    todo = list(seen)
    while todo:
        j = todo.pop()
        for i in np.flatnonzero(A[:, j] > 0):
            if int(i) not in seen:
                seen.add(int(i))
                todo.append(int(i))
    return seen


def has_directed_spanning_tree(A) -> bool:
    """True iff some root reaches every node (Section 2.6.1): the condition for consensus of
    (2.56), equivalent to a simple zero eigenvalue of L."""
    n = len(A)
    return any(len(reachable_from(A, r)) == n for r in range(n))


def tracks_reference(A, g) -> bool:
    """True iff every node is reachable from the pinned nodes (g_i > 0): the condition for the
    leader-follower consensus (2.61)-(2.62), equivalent to Re eig(L + G) > 0."""
    pinned = np.flatnonzero(np.asarray(g) > 0)
    return len(pinned) > 0 and len(reachable_from(A, [int(k) for k in pinned])) == len(A)


def consensus_value(A, x0) -> float:
    """c = sum_i p_i x_i(0) (2.59), p the left null vector of L normalised to sum p_i = 1 (2.60, A1).
    Raises ValueError without a directed spanning tree (no unique consensus)."""
    if not has_directed_spanning_tree(A):
        raise ValueError("no directed spanning tree: the consensus value depends on more than x0")
    L = laplacian(A)
    w, V = np.linalg.eig(L.T)
    p = np.real(V[:, np.argmin(np.abs(w))])
    return float(p @ np.asarray(x0, float) / p.sum())


def remove_links_from(A, nodes) -> np.ndarray:
    """A copy of A without every link originating at ``nodes`` (columns zeroed): the link-loss
    scenarios of Table 2.4."""
    A = np.array(A, float)
    A[:, list(nodes)] = 0.0
    return A


@dataclass(frozen=True)
class CommGraph:
    """A communication graph by agent name: ``edges`` (src, dst, a_ij) with information flowing
    src -> dst (a_ij is dst's weight on src), and the pinning gains g_i of the leaders (2.61)."""

    agents: tuple[str, ...]
    edges: tuple[tuple[str, str, float], ...]
    pinning: dict[str, float] = field(default_factory=dict)

    def in_neighbours(self, dg: str) -> dict[str, float]:
        """N_i with a_ij: the agents ``dg`` receives from."""
        return {s: a for s, d, a in self.edges if d == dg}

    def out_neighbours(self, dg: str) -> list[str]:
        return [d for s, d, _ in self.edges if s == dg]

    def adjacency(self) -> np.ndarray:
        return adjacency(self.edges, self.agents)


def chain(agents) -> tuple[tuple[str, str, float], ...]:
    """The directed chain DG1 -> DG2 -> ... (Fig. C.3)."""
    return tuple((agents[i - 1], agents[i], 1.0) for i in range(1, len(agents)))


def ring(agents) -> tuple[tuple[str, str, float], ...]:
    """The undirected ring: each agent talks to both neighbours, the last closing the loop."""
    n = len(agents)
    forward = tuple((agents[i], agents[(i + 1) % n], 1.0) for i in range(n))
    return forward + tuple((d, s, a) for s, d, a in forward)


def agent_name(token: str, agents) -> str:
    """A converter named in full ("DG3") or by its number ("3" for DG3)."""
    token = token.strip()
    if token in agents:
        return token
    if token.isdigit() and f"DG{token}" in agents:
        return f"DG{token}"
    raise ValueError(f"{token!r} is not a converter (known: {', '.join(agents)}; a number n means DGn)")


def parse_edges(spec, agents) -> list[tuple[str, str]]:
    """Directed (src, dst) pairs from "A->B" (one direction), "A-B" (both), a comma-separated string
    of these or a list of such strings; names in full or as numbers (3 = DG3); duplicates removed."""
    parts = spec.split(",") if isinstance(spec, str) else list(spec)
    out: list[tuple[str, str]] = []
    for part in parts:
        if not isinstance(part, str):
            raise ValueError(f"link {part!r} must be a string 'A->B' or 'A-B'")
        if "->" in part:
            a, b = part.split("->", 1)
            pairs = [(a, b)]
        elif "-" in part:
            a, b = part.split("-", 1)
            pairs = [(a, b), (b, a)]
        else:
            raise ValueError(f"link {part.strip()!r} must be 'A->B' (directed) or 'A-B' (both directions)")
        for a, b in pairs:
            e = (agent_name(a, agents), agent_name(b, agents))
            if e[0] == e[1]:
                raise ValueError(f"link {part.strip()!r} joins {e[0]} to itself")
            if e not in out:
                out.append(e)
    return out
