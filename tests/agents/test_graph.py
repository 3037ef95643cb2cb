"""Graph utilities against Table 2.4 (spec 02b 10.4) and the 69-bus chain (spec 02b 9.1)."""

import numpy as np
import pytest

from gridswarm.agents import graph

RING = [[0, 1, 0, 1], [1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0]]  # (2.99)
G1 = [1, 0, 0, 0]  # DG1 leader


def test_orientation_from_edges():
    A = graph.adjacency([("DG1", "DG2", 1.0), ("DG2", "DG3", 2.0)], ["DG1", "DG2", "DG3"])
    assert A[1, 0] == 1.0 and A[2, 1] == 2.0 and A[0, 1] == 0.0  # a_ij: i receives from j
    assert graph.in_neighbours(A, 2) == [1] and graph.in_neighbours(A, 0) == []
    assert graph.in_degree(A).tolist() == [0, 1, 2] and graph.out_degree(A).tolist() == [1, 2, 0]
    assert np.allclose(graph.laplacian(A) @ np.ones(3), 0)
    assert graph.reachable_from(A, 0) == {0, 1, 2} and graph.reachable_from(A, 2) == {2}
    with pytest.raises(ValueError):
        graph.adjacency([("DG1", "DG1", 1.0)], ["DG1"])


@pytest.mark.parametrize(
    "lost, matrix, eigs, tree",
    [
        ((), [[3, -1, 0, -1], [-1, 2, -1, 0], [0, -1, 2, -1], [-1, 0, -1, 2]], [0.186394, 2, 2.470683, 4.342923], True),
        ((1,), [[2, 0, 0, -1], [-1, 2, -1, 0], [0, 0, 1, -1], [-1, 0, -1, 2]], [0.198062, 1.554958, 2, 3.246980], True),
        ((1, 3), [[1, 0, 0, 0], [-1, 2, -1, 0], [0, 0, 0, 0], [-1, 0, -1, 2]], [0, 1, 2, 2], False),
    ],
)
def test_table_2_4(lost, matrix, eigs, tree):
    A = graph.remove_links_from(RING, lost)
    M = graph.pinned_laplacian(A, G1)
    assert np.array_equal(M, matrix)
    lam = np.sort(np.linalg.eigvals(M).real)
    assert np.allclose(lam, eigs, atol=1e-6)
    assert graph.has_directed_spanning_tree(A) is tree
    assert graph.tracks_reference(A, G1) is tree
    assert bool(np.min(lam) > 1e-9) is tree  # verdict agrees with Re eig(L + G) > 0


@pytest.mark.parametrize("lost, eigs", [((), [0, 2, 2, 4]), ((1,), [0, 1, 2, 3]), ((1, 3), [0, 0, 2, 2])])
def test_unpinned_laplacian_eigs(lost, eigs):
    lam = np.sort(np.linalg.eigvals(graph.laplacian(graph.remove_links_from(RING, lost))).real)
    assert np.allclose(lam, eigs, atol=1e-9)


def test_ieee69_chain_single_jordan_block():
    names = [f"DG{i}" for i in range(1, 8)]
    A = graph.adjacency([(names[i - 1], names[i], 1.0) for i in range(1, 7)], names)
    M = graph.pinned_laplacian(A, [1, 0, 0, 0, 0, 0, 0])
    assert np.array_equal(M, np.eye(7) - np.eye(7, k=-1))  # all eigenvalues exactly 1
    N = M - np.eye(7)
    assert np.any(np.linalg.matrix_power(N, 6)) and not np.any(np.linalg.matrix_power(N, 7))  # one Jordan block
    assert np.allclose(np.linalg.eigvals(M), 1, atol=1e-2)  # defective: eig is accurate to eps^(1/7) only
    assert graph.has_directed_spanning_tree(A) and graph.reachable_from(A, 0) == set(range(7))
    assert not graph.has_directed_spanning_tree(graph.remove_links_from(A, [3]))


def test_consensus_value():
    x0 = np.array([1.0, 2.0, 3.0, 6.0])
    assert graph.consensus_value(RING, x0) == pytest.approx(3.0)  # balanced: the mean
    names = ["a", "b", "c"]
    chain = graph.adjacency([("a", "b", 1), ("b", "c", 1)], names)
    assert graph.consensus_value(chain, [5.0, 1.0, 2.0]) == pytest.approx(5.0)  # the root's value
    A = graph.adjacency([("a", "b", 1), ("b", "a", 1), ("b", "c", 1)], names)  # c follows, a-b average
    x = np.array([1.0, 3.0, -7.0])
    for _ in range(20000):  # Euler of (2.56) reaches the predicted value
        x = x - 1e-3 * graph.laplacian(A) @ x
    assert np.allclose(x, graph.consensus_value(A, [1.0, 3.0, -7.0]), atol=1e-6)
    with pytest.raises(ValueError):
        graph.consensus_value(graph.remove_links_from(RING, (1, 3)), x0)
