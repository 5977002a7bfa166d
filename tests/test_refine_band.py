"""The refinement in a band of a large mesh: fixed faces' moments summed once, band-only work, same result."""

import numpy as np
import pytest
import scipy.sparse as sp

import nearrigid
from nearrigid.validate import compact_labels
from nearrigid.paper.clustering import merge_islands
from nearrigid.geometry import fit_weighted_rigid_motions
from nearrigid.refinement import active_moments as active_module
from nearrigid.refinement import energy as energy_module
from nearrigid.refinement import expansion as expansion_module
from nearrigid.refinement import moments as moments_module
from nearrigid.refinement.energy import RigidEnergy
from nearrigid.refinement.refine import refine
from helpers import grown

# The module, not the function nearrigid re-exports under the same name.


@pytest.fixture(scope="module")
def creature():
    anim = nearrigid.articulated_animation(target_faces=2500, n_frames=12, seed=5)
    g = nearrigid.dual_graph(anim.frames[0], anim.faces)
    D = nearrigid.deformation_distance(anim.frames, anim.faces, g)
    return anim, g, D


def _band(graph, labels, rings):
    """Faces within ``rings`` dual rings of a part boundary."""
    cross = labels[graph.pairs[:, 0]] != labels[graph.pairs[:, 1]]
    band = np.zeros(graph.n_faces, dtype=bool)
    band[graph.pairs[cross].ravel()] = True
    A = graph.matrix(1.0)
    for _ in range(rings - 1):
        band |= (A @ band.astype(np.float64)) > 0
    return band


def _node_graph(creature, labels, active):
    anim, g, D = creature
    return expansion_module.NodeGraph(g, labels, active, RigidEnergy(anim.frames, anim.faces, g, D).pair_weight)


def test_summed_moments_are_the_weighted_vertex_rows(creature):
    anim, g, D = creature
    en = RigidEnergy(anim.frames, anim.faces, g, D)
    n = anim.frames.shape[1]
    rng = np.random.default_rng(0)
    S = sp.random(4, n, density=0.3, random_state=rng, format="csr")
    expected = S @ en.vertex_rows(np.arange(n))
    np.testing.assert_allclose(en.summed_moments(S), expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())


@pytest.mark.parametrize("table", [True, False])
def test_band_fits_and_costs_equal_the_direct_ones(creature, monkeypatch, table):
    anim, g, D = creature
    if not table:
        monkeypatch.setattr(energy_module, "_MOMENT_VALUES", 0)
    X, F, truth = anim.frames, anim.faces, anim.face_parts
    K = int(truth.max()) + 1
    en = RigidEnergy(X, F, g, D)
    assert (en.face_moments is not None) == table
    active = np.flatnonzero(_band(g, truth, 3))
    am = active_module.ActiveMoments.build(en, truth, active, K)
    # Any labelling that differs from the one the helper was built with on the band only.
    moved = truth.copy()
    rng = np.random.default_rng(1)
    moved[active] = rng.integers(0, K, len(active))
    R, t, sq = am.fit(moved[active])
    # The reference: the weighted Kabsch fit of the whole labelling from scratch.
    R0, t0, sq0 = fit_weighted_rigid_motions(X, np.repeat(moved, 3), F.ravel(), np.repeat(g.face_area / 3.0, 3), K, residuals=True)
    np.testing.assert_allclose(R, R0, atol=1e-9)
    np.testing.assert_allclose(t, t0, atol=1e-9)
    np.testing.assert_allclose(sq, sq0, rtol=1e-7, atol=1e-12 * sq0.max())
    # Costs of the band faces under perturbed motions (every term of the expanded square matters),
    # against the per-vertex residuals evaluated directly.
    t = t + 0.01 * rng.standard_normal(t.shape)
    tri = F[active]
    pred = np.einsum("ktab,fcb->kftca", R, X[0][tri]) + t[:, None, :, None, :]
    resid = ((pred - np.swapaxes(X[:, tri], 0, 1)[None]) ** 2).sum(axis=-1).mean(axis=(2, 3))  # (K, f)
    direct = (g.face_area[active] / en.total_area * en.scale)[:, None] * resid.T
    np.testing.assert_allclose(am.costs(R, t), direct, rtol=1e-8, atol=1e-10 * direct.max())


def test_with_every_face_active_the_costs_are_those_of_a_copy_of_the_rows_bit_for_bit(creature):
    # Every face active: the table itself stands for the copy of its rows (a product's bits do not
    # depend on where its rows are stored), so a whole refinement's costs are what they were.
    anim, g, D = creature
    en = RigidEnergy(anim.frames, anim.faces, g, D)
    labels = anim.face_parts.astype(np.int64)
    K = int(labels.max()) + 1
    m = len(anim.faces)
    am = active_module.ActiveMoments.build(en, labels, np.arange(m), K)
    assert am.rows is en.face_moments
    rng = np.random.default_rng(3)
    R, t, _ = am.fit(labels)
    for trial in range(3):
        tt = t + 0.01 * rng.standard_normal(t.shape)
        copy = en.face_moments.take(np.arange(m), axis=0) @ en.residual_coefficients(R, tt)
        expected = copy * (en.scale / (en.total_area * en.T))
        assert am.costs(R, tt).tobytes() == expected.tobytes()


def test_band_refinement_is_the_same_on_every_path(creature, monkeypatch):
    anim, g, D = creature
    X, F, truth = anim.frames, anim.faces, anim.face_parts
    start = grown(g, truth, 3)
    band = _band(g, start, 6)
    assert 0.1 < band.mean() < 0.9
    kw = dict(D=D, graph=g, active=band)
    table = refine(X, F, start, **kw)
    monkeypatch.setattr(energy_module, "_MOMENT_VALUES", 0)
    rows = refine(X, F, start, **kw)  # band vertex rows and the fixed faces' summed moments
    monkeypatch.setattr(active_module, "_ACTIVE_VALUES", 0)
    direct = refine(X, F, start, **kw)  # direct fits and per-vertex residuals every round
    for r in (rows, direct):
        np.testing.assert_array_equal(r.labels, table.labels)
        np.testing.assert_allclose(r.energy, table.energy, rtol=1e-9)
    assert table.moves > 0
    np.testing.assert_array_equal(table.labels[~band], compact_labels(start)[~band])  # refine numbers parts by first face
    assert np.all(np.diff(table.energy) <= 1e-9 * table.energy[0])
    assert table.energy[-1] < 0.95 * table.energy[0]
    n_pieces, _ = g.label_components(table.labels)
    assert n_pieces == table.n_parts == int(start.max()) + 1
    assert nearrigid.adjusted_rand_index(table.labels, truth) > nearrigid.adjusted_rand_index(start, truth)


def test_candidates_are_the_labels_within_the_rings(creature):
    anim, g, D = creature
    labels = anim.face_parts
    K = int(labels.max()) + 1
    ng = _node_graph(creature, labels, _band(g, labels, 4))
    lab = ng.node_label
    for rings in (1, 3, 7):
        reach = sp.csr_matrix((np.ones(ng.n_nodes), (np.arange(ng.n_nodes), lab)), shape=(ng.n_nodes, K))
        step = ng.adjacency + sp.identity(ng.n_nodes, format="csr")
        for _ in range(rings):
            reach = step @ reach
        reach = reach.toarray() > 0
        got = expansion_module._candidates(ng, lab, K, rings)
        for k in range(K):
            np.testing.assert_array_equal(got[k], np.flatnonzero(reach[:, k]))


def test_local_island_merge_equals_the_whole_graph_one(creature):
    anim, g, D = creature
    labels = merge_islands(g, anim.face_parts)  # the generator's parts may come in pieces; the sweeps' never do
    assert g.label_components(labels)[0] == int(labels.max()) + 1
    K = int(labels.max()) + 1
    ng = _node_graph(creature, labels, np.ones(g.n_faces, dtype=bool))
    rng = np.random.default_rng(2)
    checked = 0
    for _ in range(20):
        a, b = rng.choice(K, 2, replace=False)
        # Scatter faces of part a into part b: b gets islands inside a, a may fall apart.
        inside = np.flatnonzero(labels == a)
        new = labels.copy()
        new[rng.choice(inside, max(1, len(inside) // 6), replace=False)] = b
        which = np.array(sorted((a, b)))
        if expansion_module._connected(ng, new, which):
            continue
        checked += 1
        np.testing.assert_array_equal(expansion_module._merge_islands_of(ng, new, which), merge_islands(ng.graph, new))
    assert checked >= 10


def test_energy_change_is_the_difference_of_energies(creature):
    anim, g, D = creature
    labels = anim.face_parts
    K = int(labels.max()) + 1
    ng = _node_graph(creature, labels, _band(g, labels, 3))
    rng = np.random.default_rng(3)
    cost = rng.uniform(0.0, 1.0, (ng.n_active, K))
    old = ng.node_label
    for _ in range(5):
        new = old.copy()
        pick = rng.choice(ng.n_nodes, 50, replace=False)
        new[pick] = rng.integers(0, K, 50)
        expected = expansion_module._node_energy(ng, new, cost) - expansion_module._node_energy(ng, old, cost)
        np.testing.assert_allclose(expansion_module._energy_change(ng, old, new, cost), expected, rtol=1e-9, atol=1e-12)


def test_energy_change_of_a_fixed_patch_is_its_edges_only(creature):
    # A fixed patch node has no data cost: relabelling it changes only the cut (as _node_energy counts it).
    anim, g, D = creature
    labels = anim.face_parts
    K = int(labels.max()) + 1
    ng = _node_graph(creature, labels, _band(g, labels, 3))
    assert ng.n_nodes > ng.n_active
    cost = np.random.default_rng(5).uniform(0.0, 1.0, (ng.n_active, K))
    old = ng.node_label
    for node in (ng.n_active, ng.n_nodes - 1):
        new = old.copy()
        new[node] = (old[node] + 1) % K
        expected = expansion_module._node_energy(ng, new, cost) - expansion_module._node_energy(ng, old, cost)
        assert expected != 0.0
        np.testing.assert_allclose(expansion_module._energy_change(ng, old, new, cost), expected, rtol=1e-9, atol=1e-12)


def test_blocks_of_a_few_vertices_give_the_same_moments_fits_and_costs(creature, monkeypatch):
    # The vertex loops work in blocks of _BLOCK_VALUES values: blocks of a handful of vertices
    # (many blocks, a last partial one) must give what one block gives.
    anim, g, D = creature
    n = anim.frames.shape[1]
    whole = RigidEnergy(anim.frames, anim.faces, g, D).vertex_rows(np.arange(n))
    monkeypatch.setattr(moments_module, "BLOCK_VALUES", 13 * anim.frames.shape[0] * 7 + 5)
    rows = RigidEnergy(anim.frames, anim.faces, g, D).vertex_rows(np.arange(n))
    np.testing.assert_allclose(rows, whole, rtol=1e-12, atol=1e-12 * np.abs(whole).max())
    test_band_fits_and_costs_equal_the_direct_ones(creature, monkeypatch, table=False)


def test_with_every_face_active_the_node_graph_is_the_dual_graph(creature):
    anim, g, D = creature
    labels = anim.face_parts
    ng = _node_graph(creature, labels, np.ones(g.n_faces, dtype=bool))
    assert ng.n_nodes == ng.n_active == g.n_faces
    np.testing.assert_array_equal(ng.node, np.arange(g.n_faces))
    np.testing.assert_array_equal(ng.pairs, g.pairs)
    np.testing.assert_allclose(ng.graph.edge_length, g.edge_length, rtol=1e-12)
    np.testing.assert_allclose(ng.graph.face_area, g.face_area, rtol=1e-12)
    np.testing.assert_allclose(ng.weight, RigidEnergy(anim.frames, anim.faces, g, D).pair_weight, rtol=1e-12)
    np.testing.assert_array_equal(ng.node_label, labels)


def test_node_graph_contracts_each_fixed_same_label_patch_to_one_node(creature):
    # A band around part 0 only: elsewhere fixed faces of different parts touch.
    anim, g, D = creature
    labels = anim.face_parts
    p, q = g.pairs[:, 0], g.pairs[:, 1]
    near0 = np.zeros(g.n_faces, dtype=bool)
    near0[g.pairs[(labels[p] != labels[q]) & ((labels[p] == 0) | (labels[q] == 0))].ravel()] = True
    ng = _node_graph(creature, labels, near0)
    fixed = ~near0
    np.testing.assert_array_equal(ng.node_label[ng.node], labels)
    np.testing.assert_array_equal(ng.node[near0], np.arange(ng.n_active))
    _, patch = g.components(fixed[p] & fixed[q] & (labels[p] == labels[q]))
    pairs = np.unique(np.stack([ng.node[fixed], patch[fixed]], axis=1), axis=0)
    assert len(pairs) == len(np.unique(ng.node[fixed])) == len(np.unique(patch[fixed]))  # one node per patch
    assert np.all(ng.node[fixed] >= ng.n_active)


def test_summed_moments_of_a_few_vertices_with_signed_weights_are_their_rows(creature):
    anim, g, D = creature
    en = RigidEnergy(anim.frames, anim.faces, g, D)
    n = anim.frames.shape[1]
    rng = np.random.default_rng(9)
    vertices = np.sort(rng.choice(n, 40, replace=False))
    S = sp.random(3, len(vertices), density=0.5, random_state=rng, format="csr")
    S.data -= 0.5  # a change of parts: weights of both signs
    expected = S @ en.vertex_rows(vertices)
    np.testing.assert_allclose(en.summed_moments(S, vertices), expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())


def test_later_rounds_search_again_only_the_labels_that_moved(creature, monkeypatch):
    # refine carries the expansions' candidates from round to round: only its first search is of
    # every label, every later one (a later round's first sweep too) of the labels whose nodes
    # changed, and the candidates and the result are those of fresh searches.
    anim, g, D = creature
    X, F = anim.frames, anim.faces
    start = grown(g, anim.face_parts, 3)
    kw = dict(D=D, graph=g, active=_band(g, start, 6), max_iterations=3, max_sweeps=2)
    plain = refine(X, F, start, **kw)
    searched = []
    original = expansion_module._candidates

    def counting(ng, labels, K, rings, stale=None, previous=None):
        searched.append(previous is None)
        out = original(ng, labels, K, rings, stale, previous)
        fresh = original(ng, labels, K, rings)
        for k in range(K):
            np.testing.assert_array_equal(out[k], fresh[k])
        return out

    monkeypatch.setattr(expansion_module, "_candidates", counting)
    carried = refine(X, F, start, **kw)
    np.testing.assert_array_equal(carried.labels, plain.labels)
    np.testing.assert_array_equal(carried.energy, plain.energy)
    assert carried.energy.size >= 3  # at least two rounds of expansions
    assert searched[0] and not any(searched[1:]), searched  # every label searched once, in the first sweep only
