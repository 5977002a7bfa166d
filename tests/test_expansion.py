"""α-expansion on the node graph (nearrigid.refinement.expansion): the public sweeps and the graph they run on."""

import numpy as np
import scipy.sparse as sp

import nearrigid
from nearrigid.refinement import expansion as expansion_module
from nearrigid.refinement.expansion import NodeGraph, _best_expansion, _node_energy, expansion


def _strip(n):
    """A 1 x ``n`` strip of unit squares, two triangles each (faces ``2 c``, ``2 c + 1`` of cell ``c``)."""
    x = np.arange(n + 1.0)
    V = np.concatenate([np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1), np.stack([x, np.ones_like(x), np.zeros_like(x)], 1)])
    c = np.arange(n)
    F = np.concatenate([np.stack([c, c + 1, c + n + 2], 1), np.stack([c, c + n + 2, c + n + 1], 1)], axis=1).reshape(-1, 3)
    return V, F


def test_sweeps_reach_the_labelling_the_costs_ask_for_and_lower_the_energy_every_move():
    V, F = _strip(12)
    g = nearrigid.dual_graph(V, F)
    cell = np.arange(len(F)) // 2
    start = (cell >= 2).astype(np.int64)  # the cut at cell 2
    want = (cell >= 8).astype(np.int64)  # the costs' cut at cell 8
    cost = np.where(np.arange(2)[None, :] == want[:, None], 0.0, 1.0)
    ng = NodeGraph(g, start, np.ones(len(F), dtype=bool), np.full(g.n_edges, 0.01))
    before = _node_energy(ng, ng.node_label, cost)
    out, moves = expansion(ng, ng.node_label, cost, 2, 64, 5, keep_all=True)
    np.testing.assert_array_equal(out[ng.node], want)
    assert moves >= 1 and _node_energy(ng, out, cost) < before
    again, more = expansion(ng, out, cost, 2, 64, 5, keep_all=True)
    np.testing.assert_array_equal(again, out)  # at the optimum nothing moves
    assert more == 0


def test_no_label_is_lost_with_keep_all_and_one_may_be_without_it():
    V, F = _strip(6)
    g = nearrigid.dual_graph(V, F)
    cell = np.arange(len(F)) // 2
    start = np.where(cell < 3, 0, np.where(cell < 4, 1, 2))  # part 1: one cell between 0 and 2
    cost = np.zeros((len(F), 3))
    cost[:, 1] = 5.0  # nobody wants part 1
    ng = NodeGraph(g, start, np.ones(len(F), dtype=bool), np.full(g.n_edges, 0.01))
    kept, _ = expansion(ng, ng.node_label, cost, 3, 64, 3, keep_all=True)
    assert set(np.unique(kept)) == {0, 1, 2}
    lost, moves = expansion(ng, ng.node_label, cost, 3, 64, 3, keep_all=False)
    assert moves >= 1 and 1 not in set(np.unique(lost))


def test_a_move_changes_only_the_nodes_offered_and_the_input_is_not_modified():
    V, F = _strip(8)
    g = nearrigid.dual_graph(V, F)
    labels = np.zeros(len(F), dtype=np.int64)
    labels[8:] = 1
    ng = NodeGraph(g, labels, np.ones(len(F), dtype=bool), np.zeros(g.n_edges))
    cost = np.zeros((len(F), 2))
    cost[:, 0] = 1.0  # every node would rather be 1
    lab = ng.node_label.copy()
    nodes = np.array([0, 3, 5])
    flip = _best_expansion(ng, lab, cost, 1, nodes)
    np.testing.assert_array_equal(np.sort(flip), nodes)
    np.testing.assert_array_equal(lab, ng.node_label)


def test_edges_at_are_the_dual_edges_touching_the_nodes():
    a = nearrigid.articulated_animation(target_faces=800, n_frames=2, seed=4)
    g = nearrigid.dual_graph(a.frames[0], a.faces)
    rng = np.random.default_rng(0)
    active = rng.random(g.n_faces) < 0.5
    ng = NodeGraph(g, a.face_parts.astype(np.int64), active, np.ones(g.n_edges))
    for nodes in (np.array([0]), np.unique(rng.integers(0, ng.n_nodes, 40)), np.arange(ng.n_nodes)):
        want = np.flatnonzero(np.isin(ng.pairs, nodes).any(axis=1))
        np.testing.assert_array_equal(ng.edges_at(nodes), want)
    # Contracted fixed patches keep the total boundary weight: every dual edge across two nodes counted once.
    node = ng.node
    across = node[g.pairs[:, 0]] != node[g.pairs[:, 1]]
    np.testing.assert_allclose(ng.weight.sum(), np.count_nonzero(across), rtol=1e-12)


def _creature_node_graph():
    """A small creature's dual graph, its known parts made connected, their count and an all-active node graph."""
    a = nearrigid.articulated_animation(target_faces=800, n_frames=2, seed=4)
    g = nearrigid.dual_graph(a.frames[0], a.faces)
    start = nearrigid.merge_islands(g, a.face_parts.astype(np.int64))
    return g, start, int(start.max()) + 1, NodeGraph(g, start, np.ones(len(a.faces), dtype=bool), np.full(g.n_edges, 1e-3))


def test_a_memo_carries_the_candidates_of_the_labels_it_names_and_changes_nothing():
    # Rounds of refine share one memo: each call's result is the call's without it, and the
    # candidates carried are exactly those of the labelling the memo names (labels that lost
    # nodes and labels that gained some are both searched again).
    g, start, K, ng = _creature_node_graph()
    rng = np.random.default_rng(1)
    memo, labels, plain = {}, ng.node_label, ng.node_label
    for round_ in range(3):
        cost = rng.random((ng.n_active, K))
        labels, moves = expansion(ng, labels, cost, K, 2, 1, keep_all=True, memo=memo)
        plain, plain_moves = expansion(ng, plain, cost, K, 2, 1, keep_all=True)
        np.testing.assert_array_equal(labels, plain)
        assert moves == plain_moves and moves >= 1
        fresh = expansion_module._candidates(ng, memo["labels"], K, 2)
        for k in range(K):
            np.testing.assert_array_equal(memo["candidates"][k], fresh[k])
        if round_:
            assert not np.array_equal(memo["labels"], ng.node_label)


def _ball_reference(ng, labels, k, rings):
    """The nodes within ``rings`` unit steps of label ``k``'s nodes, by scipy's Dijkstra (what the candidates must be)."""
    from scipy.sparse.csgraph import dijkstra

    src = np.flatnonzero(labels == k)
    if src.size == 0:
        return src
    d = dijkstra(ng.adjacency, directed=True, indices=src, min_only=True, limit=rings + 0.5)
    return np.flatnonzero(np.isfinite(d))


def test_candidates_are_the_balls_of_rings_around_each_label_and_stale_ones_only_are_searched_again():
    a = nearrigid.articulated_animation(target_faces=800, n_frames=2, seed=4)
    g = nearrigid.dual_graph(a.frames[0], a.faces)
    rng = np.random.default_rng(3)
    active = rng.random(g.n_faces) < 0.7
    start = nearrigid.merge_islands(g, a.face_parts.astype(np.int64))
    K = int(start.max()) + 2  # the last label has no nodes: its ball is empty
    ng = NodeGraph(g, start, active, np.ones(g.n_edges))
    labels = ng.node_label
    for rings in (0, 1, 3, 64):
        got = expansion_module._candidates(ng, labels, K, rings)
        for k in range(K):
            np.testing.assert_array_equal(got[k], _ball_reference(ng, labels, k, rings))
        assert got[K - 1].size == 0
    previous = expansion_module._candidates(ng, labels, K, 2)
    moved = labels.copy()
    moved[:ng.n_active][moved[:ng.n_active] == 0] = 1
    stale = np.zeros(K, dtype=bool)
    stale[[0, 1]] = True
    again = expansion_module._candidates(ng, moved, K, 2, stale, previous)
    for k in range(K):
        if stale[k]:
            np.testing.assert_array_equal(again[k], _ball_reference(ng, moved, k, 2))
        else:
            assert again[k] is previous[k]


def test_offers_whose_outcome_cannot_have_changed_are_not_made_again_and_the_sweeps_end_the_same(monkeypatch):
    # The sweeps skip an offer whose cut would read the same labels as when it flipped nothing:
    # the result must be that of making every offer (here: the cuts counted and compared).
    g, start, K, ng = _creature_node_graph()
    rng = np.random.default_rng(5)
    calls = []
    real = expansion_module._best_expansion

    def counted(*args):
        calls.append(args[3])
        return real(*args)

    monkeypatch.setattr(expansion_module, "_best_expansion", counted)
    cost = rng.random((ng.n_active, K))
    got, moves = expansion(ng, ng.node_label, cost, K, 2, 6, keep_all=True)
    made = len(calls)

    # Reference: the same sweeps with every offer made.
    calls.clear()
    monkeypatch.setattr(expansion_module, "_OFFERS_REMEMBERED", False)
    want, want_moves = expansion(ng, ng.node_label, cost, K, 2, 6, keep_all=True)
    np.testing.assert_array_equal(got, want)
    assert moves == want_moves and moves >= 1
    assert made < len(calls)  # some offers were skipped


def test_an_expansion_is_the_best_of_all_switches_of_the_offered_nodes_also_where_none_pays():
    # Brute force over every subset of the offered nodes on a small strip: the cut's switch
    # has the least energy, including the offers the cost bound answers without a cut.
    V, F = _strip(5)
    g = nearrigid.dual_graph(V, F)
    rng = np.random.default_rng(7)
    for trial in range(40):
        start = np.minimum(np.arange(len(F)) // 4, 2)
        ng = NodeGraph(g, start, np.ones(len(F), dtype=bool), rng.random(g.n_edges) * 0.5)
        scale = 0.05 if trial % 2 else 3.0  # small cost differences: cuts; large ones: the bound
        cost = rng.random((len(F), 3)) * scale
        labels = ng.node_label
        for label in range(3):
            nodes = np.flatnonzero(labels != label)[:9]
            flip = _best_expansion(ng, labels, cost, label, nodes)
            assert np.isin(flip, nodes).all()
            new = labels.copy()
            new[flip] = label
            got = _node_energy(ng, new, cost)
            best = np.inf
            for mask in range(1 << len(nodes)):
                trial_labels = labels.copy()
                trial_labels[nodes[(mask >> np.arange(len(nodes))) & 1 == 1]] = label
                best = min(best, _node_energy(ng, trial_labels, cost))
            np.testing.assert_allclose(got, best, rtol=1e-12, atol=1e-12)


def _edge_list_expansion(ng, labels, cost, label, nodes, graph_type):
    """The expansion's cut built from the list of edges at the offered nodes, in the order of the edges.

    The form the CSR rows must reproduce bit for bit: a ``graph_type`` graph gets the same terms
    and the same edges in the same order. ``None`` where the cost bound or the unary signs decide.
    """
    K = cost.shape[1]
    c = cost[nodes, label] - cost[nodes, labels[nodes]]
    if np.all(c >= expansion_module._BOUND_MARGIN * ng.node_weight[nodes]):
        return None
    local = np.full(ng.n_nodes, -1, dtype=np.int64)
    local[nodes] = np.arange(len(nodes))
    edges = ng.edges_at(nodes)
    p, q = ng.p[edges], ng.q[edges]
    lp, lq, w, Lp, Lq = local[p], local[q], ng.weight[edges], labels[p], labels[q]
    mp, mq = lp >= 0, lq >= 0
    u = c.copy()
    one = mp & ~mq
    u += np.bincount(lp[one], weights=w[one] * ((Lq[one] != label).astype(np.float64) - (Lp[one] != Lq[one])), minlength=len(nodes))
    one = mq & ~mp
    u += np.bincount(lq[one], weights=w[one] * ((Lp[one] != label).astype(np.float64) - (Lq[one] != Lp[one])), minlength=len(nodes))
    both = mp & mq
    bp, bq, bw = lp[both], lq[both], w[both]
    A = bw * (Lp[both] != Lq[both])
    u += np.bincount(bp, weights=bw - A, minlength=len(nodes)) - np.bincount(bq, weights=bw, minlength=len(nodes))
    if np.all(u >= 0):
        return None
    g = graph_type(len(nodes), len(bp))
    ids = g.add_nodes(len(nodes))
    g.add_edges(ids[bp], ids[bq], 2.0 * bw - A, np.zeros(len(bp)))
    g.add_grid_tedges(ids, np.maximum(u, 0.0), np.maximum(-u, 0.0))
    g.maxflow()
    return nodes[g.get_grid_segments(ids)]


def test_the_cut_from_the_nodes_rows_is_the_edge_lists_bit_for_bit(monkeypatch):
    # Every edge's terms summed per node in the same order, the cut's edges in the order of the
    # edges: the same capacities, bits included, and so the same switches, on random bands
    # (fixed patches contracted), labellings, offers and cost scales (bound, signs and cuts).
    import maxflow

    real = maxflow.Graph[float]
    recorded = []

    class Recording:
        def __init__(self, *args):
            self.g, self.calls = real(*args), []
            recorded.append(self.calls)

        def add_nodes(self, n):
            return self.g.add_nodes(n)

        def add_edges(self, *args):
            self.calls.append(("edges",) + tuple(np.array(a, copy=True) for a in args))
            return self.g.add_edges(*args)

        def add_grid_tedges(self, *args):
            self.calls.append(("tedges",) + tuple(np.array(a, copy=True) for a in args))
            return self.g.add_grid_tedges(*args)

        def maxflow(self):
            return self.g.maxflow()

        def get_grid_segments(self, ids):
            return self.g.get_grid_segments(ids)

    monkeypatch.setattr(maxflow, "Graph", {float: Recording})
    a = nearrigid.articulated_animation(target_faces=800, n_frames=2, seed=4)
    g = nearrigid.dual_graph(a.frames[0], a.faces)
    start = nearrigid.merge_islands(g, a.face_parts.astype(np.int64))
    K = int(start.max()) + 1
    rng = np.random.default_rng(12)
    cuts = 0
    for trial in range(30):
        active = rng.random(g.n_faces) < (1.0 if trial % 3 == 0 else 0.6)
        ng = NodeGraph(g, start, active, rng.random(g.n_edges) * 0.01)
        labels = ng.node_label.copy()
        movable = rng.random(ng.n_active) < 0.2  # a scattered relabelling: cut edges inside the band
        labels[:ng.n_active][movable] = rng.integers(0, K, int(movable.sum()))
        cost = rng.random((ng.n_active, K)) * (0.002, 0.02, 1.0)[trial % 3]
        for label in rng.choice(K, 4, replace=False):
            nodes = np.flatnonzero(labels[:ng.n_active] != label)
            nodes = nodes[rng.random(len(nodes)) < 0.5]
            if nodes.size == 0:
                continue
            recorded.clear()
            want = _edge_list_expansion(ng, labels, cost, int(label), nodes, Recording)
            ref = list(recorded)
            recorded.clear()
            got = _best_expansion(ng, labels, cost, int(label), nodes)
            np.testing.assert_array_equal(got, nodes[:0] if want is None else want)
            assert len(recorded) == len(ref)
            for mine, theirs in zip(recorded, ref):
                cuts += 1
                assert [c[0] for c in mine] == [c[0] for c in theirs]
                for x, y in zip(mine, theirs):
                    for xa, ya in zip(x[1:], y[1:]):
                        assert xa.dtype == ya.dtype and xa.tobytes() == ya.tobytes()
    assert cuts >= 20  # the cuts were compared, not only the bounds


def test_the_nodes_rows_list_their_first_ends_then_their_second_in_edge_order():
    a = nearrigid.articulated_animation(target_faces=800, n_frames=2, seed=4)
    g = nearrigid.dual_graph(a.frames[0], a.faces)
    rng = np.random.default_rng(13)
    ng = NodeGraph(g, a.face_parts.astype(np.int64), rng.random(g.n_faces) < 0.5, rng.random(g.n_edges))
    np.testing.assert_array_equal(ng.degree, np.bincount(ng.pairs.ravel(), minlength=ng.n_nodes))
    np.testing.assert_array_equal(ng.edge_start, np.concatenate([[0], np.cumsum(ng.degree)]))
    for v in range(ng.n_nodes):
        row = slice(ng.edge_start[v], ng.edge_start[v + 1])
        e, first = ng.edge_of[row], ng.row_first[row]
        want_first, want_second = np.flatnonzero(ng.pairs[:, 0] == v), np.flatnonzero(ng.pairs[:, 1] == v)
        np.testing.assert_array_equal(e, np.concatenate([want_first, want_second]))
        np.testing.assert_array_equal(first, np.arange(len(e)) < len(want_first))
        np.testing.assert_array_equal(ng.row_weight[row], ng.weight[e])
        np.testing.assert_array_equal(ng.neighbours[row], np.where(first, ng.pairs[e, 1], ng.pairs[e, 0]))


def test_among_is_isin_for_non_negative_labels():
    rng = np.random.default_rng(9)
    for _ in range(50):
        labels = rng.integers(0, 12, int(rng.integers(1, 60)))
        which = rng.integers(0, 20, int(rng.integers(0, 5)))  # members past the largest label too
        np.testing.assert_array_equal(expansion_module._among(labels, which), np.isin(labels, which))


def test_row_entries_are_every_entry_of_the_rows_in_row_order():
    from nearrigid.refinement.expansion import row_entries

    rng = np.random.default_rng(3)
    A = sp.random(40, 40, density=0.15, format="csr", random_state=4)
    for rows in (np.array([], dtype=np.int64), np.array([5]), rng.choice(40, 12, replace=False), np.array([7, 7, 2])):
        want = np.concatenate([np.arange(A.indptr[r], A.indptr[r + 1]) for r in rows] + [np.zeros(0, dtype=np.int64)])
        np.testing.assert_array_equal(row_entries(A.indptr, rows), want)
        np.testing.assert_array_equal(row_entries(A.indptr, rows, np.diff(A.indptr)[rows]), want)
