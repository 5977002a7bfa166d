"""The shortcuts the default run takes instead of scipy's general paths give scipy's answers exactly."""

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components

from nearrigid import dual_graph
from nearrigid.paper.dual_graph import graph_components, pattern_components
from nearrigid.paper.features import _free_components, _masked_pattern
from nearrigid.testing.synthetic import articulated_animation


@pytest.fixture(scope="module")
def creature_graph():
    a = articulated_animation("quadruped", n_frames=3, target_faces=1500, seed=2)
    return dual_graph(a.frames[0], a.faces)


@pytest.mark.parametrize("kernel", [True, False])
def test_graph_and_pattern_components_equal_scipys_count_and_numbering(monkeypatch, kernel):
    # With scipy's labelling called directly, and through connected_components where it is missing;
    # from edge lists, from symmetric CSR patterns and from one-way patterns with their transposes.
    import nearrigid.paper.dual_graph as dg

    if not kernel:
        monkeypatch.setattr(dg, "_COMPONENTS_KERNEL", None)
    else:
        assert dg._COMPONENTS_KERNEL is not None  # this scipy has it: the fast path is the one tested
    assert graph_components(0, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))[0] == 0
    rng = np.random.default_rng(7)
    for k in range(300):
        # Past 65536 nodes the rows are sorted as int64 instead of uint16.
        n = int(rng.integers(1, 40)) if k % 100 else int(rng.integers(65530, 65600))
        e = int(rng.integers(0, 60))
        # Unsorted ends, repeated edges, self-loops and isolated nodes.
        i, j = rng.integers(0, n, e), rng.integers(0, n, e)
        want = connected_components(sp.csr_matrix((np.ones(e), (i, j)), shape=(n, n)), directed=False)
        one_way = sp.csr_matrix((np.ones(e), (i, j)), shape=(n, n))
        both, back = (one_way + one_way.T).tocsr(), one_way.T.tocsr()
        for got in (graph_components(n, i, j), pattern_components(both.indices, both.indptr),
                    pattern_components(one_way.indices, one_way.indptr, transpose=(back.indices, back.indptr))):
            assert got[0] == want[0] and got[1].dtype == want[1].dtype
            np.testing.assert_array_equal(got[1], want[1])


def test_a_private_kernel_that_answers_otherwise_is_not_used(monkeypatch):
    # scipy's kernel is a private name: one whose arguments or numbering changed leaves the public path.
    import scipy.sparse.csgraph._traversal as traversal

    import nearrigid.paper.dual_graph as dg

    real = traversal._connected_components_undirected
    assert dg._undirected_components_kernel() is real

    def renumbered(*args):
        count = real(*args)
        args[-1][:] = args[-1][::-1]
        return count

    def other_arguments(indices, indptr, labels):
        return 0

    for fake in (renumbered, other_arguments):
        monkeypatch.setattr(traversal, "_connected_components_undirected", fake)
        assert dg._undirected_components_kernel() is None
    monkeypatch.delattr(traversal, "_connected_components_undirected")
    assert dg._undirected_components_kernel() is None


def test_dual_graph_components_of_labels_equal_scipys(creature_graph):
    g = creature_graph
    labels = np.random.default_rng(0).integers(0, 4, g.n_faces)
    p = g.pairs[labels[g.pairs[:, 0]] == labels[g.pairs[:, 1]]]
    want = connected_components(sp.csr_matrix((np.ones(len(p)), (p[:, 0], p[:, 1])), shape=(g.n_faces,) * 2), directed=False)
    got = g.label_components(labels)
    assert got[0] == want[0] > 4
    np.testing.assert_array_equal(got[1], want[1])


def test_masked_pattern_searches_visit_the_sliced_matrixs_faces_in_its_order(creature_graph):
    A = creature_graph.matrix(1.0)
    m = A.shape[0]
    rng = np.random.default_rng(3)
    for size in (1, 7, 200, m // 2, m):
        keep = np.unique(rng.choice(m, size, replace=False))
        mask = np.zeros(m, dtype=bool)
        mask[keep] = True
        indices, indptr = _masked_pattern(A, mask)
        assert indices.dtype == indptr.dtype == np.int32 and len(indptr) == m + 1
        # Its entries are those of the submatrix, row by row in the same order, with face numbers.
        sub = A[keep][:, keep]
        np.testing.assert_array_equal(indptr[keep + 1] - indptr[keep], np.diff(sub.indptr))
        np.testing.assert_array_equal(indices, keep[sub.indices])
        assert np.all(indptr[1:][~mask] == indptr[:-1][~mask])  # the other faces have no entries
        masked = sp.csr_matrix((np.ones(len(indices)), indices, indptr), shape=A.shape)
        start = int(rng.integers(len(keep)))
        np.testing.assert_array_equal(breadth_first_order(masked, keep[start], directed=True, return_predecessors=False),
                                      keep[breadth_first_order(sub, start, directed=False, return_predecessors=False)])


def test_free_components_are_the_patches_of_the_unblocked_faces(creature_graph):
    A = creature_graph.matrix(1.0)
    rng = np.random.default_rng(5)
    for frac in (0.0, 0.3, 0.7, 1.0):
        blocked = rng.random(A.shape[0]) < frac
        free = np.flatnonzero(~blocked)
        want = np.full(A.shape[0], -1, dtype=np.int64)
        if free.size:
            _, want[free] = connected_components(A[free][:, free], directed=False)
        np.testing.assert_array_equal(_free_components(A, blocked), want)


def test_one_hot_products_equal_the_csr_products_bit_for_bit():
    from nearrigid.refinement.moments import one_hot

    rng = np.random.default_rng(11)
    for n, K in ((1, 1), (50, 3), (3000, 25)):
        X = rng.standard_normal((n + 7, 9)) * 10.0 ** rng.integers(-8, 8, (n + 7, 1))
        cols = np.sort(rng.choice(n + 7, n, replace=False))
        rows = rng.integers(0, K, n)
        want = sp.csr_matrix((np.ones(n), (rows, cols)), shape=(K, n + 7)) @ X
        got = one_hot(rows, cols, (K, n + 7)) @ X
        assert np.array_equal(got, want)


def test_candidates_searched_again_for_the_changed_labels_only_equal_a_fresh_search():
    from nearrigid.refinement.expansion import NodeGraph, _candidates

    a = articulated_animation("quadruped", n_frames=3, target_faces=1500, seed=2)
    g = dual_graph(a.frames[0], a.faces)
    labels = a.face_parts.astype(np.int64)
    K = int(labels.max()) + 1
    ng = NodeGraph(g, labels, np.ones(len(labels), dtype=bool), np.ones(g.n_edges))
    before = _candidates(ng, labels, K, 3)
    # A move: a patch of label 0 next to label 1 goes to label 1.
    new = labels.copy()
    i, j = g.pairs[:, 0], g.pairs[:, 1]
    edge = np.flatnonzero((labels[i] == 0) & (labels[j] == 1))[0]
    new[g.pairs[edge, 0]] = 1
    stale = np.zeros(K, dtype=bool)
    stale[[0, 1]] = True
    got = _candidates(ng, new, K, 3, stale, before)
    want = _candidates(ng, new, K, 3)
    assert any(not np.array_equal(b, w) for b, w in zip(before, want))  # the move changed some answers
    for k in range(K):
        np.testing.assert_array_equal(got[k], want[k])
    # Labels not marked stale keep the earlier answer (here still right: their nodes did not change).
    assert all(got[k] is before[k] for k in range(2, K))
