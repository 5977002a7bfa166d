"""The global rigid-fit refinement (nearrigid.refine) and the part count (nearrigid.split_merge)."""

import numpy as np
import pytest

import nearrigid
from nearrigid.geometry import fit_weighted_rigid_motions
from nearrigid.refinement import energy as energy_module
from nearrigid.refinement import expansion as expansion_module
from nearrigid.refinement import moments as moments_module
from nearrigid.refinement.energy import RigidEnergy
from nearrigid.refinement.refine import refine
from nearrigid.refinement.split_merge import UnreachablePartCount, split_merge
from helpers import grid, grid_paired, grown, random_rotation, subdivide, turning


@pytest.fixture(scope="module")
def quadruped():
    return nearrigid.articulated_animation(target_faces=2500, n_frames=12, seed=3)


@pytest.fixture(scope="module")
def bend():
    return nearrigid.two_bone_bend(n_frames=8, target_faces=1500, angle_deg=80.0)


def _area_agreement(area, a, b) -> float:
    """Area fraction on which ``a`` (each part mapped to the ``b`` part it overlaps most) equals ``b``."""
    overlap = np.zeros((a.max() + 1, b.max() + 1))
    np.add.at(overlap, (a, b), area)
    return float(area[overlap.argmax(axis=1)[a] == b].sum() / area.sum())


def _misplaced(anim, shift):
    """Two-bone labels cut at ``x = shift`` instead of the joint at ``x = 0``."""
    c = anim.frames[0][anim.faces].mean(axis=1)
    return (c[:, 0] > shift).astype(np.int64)



def test_expanded_square_equals_direct_residuals(quadruped):
    X, F = quadruped.frames, quadruped.faces
    g = nearrigid.dual_graph(X[0], F)
    en = RigidEnergy(X, F, g, np.zeros(g.n_edges))
    L = quadruped.face_parts
    K = int(L.max()) + 1
    R, t = en.fit(L, K)
    # Perturb the motions so the parts do not fit exactly: every term of the expansion matters.
    rng = np.random.default_rng(0)
    t = t + 0.01 * rng.standard_normal(t.shape)
    v = np.arange(0, X.shape[1], 7)
    e = en.vertex_residuals(v, R, t)
    pred = np.einsum("ktab,vb->ktva", R, X[0, v]) + t[:, :, None, :]
    direct = ((pred - X[None, :, v]) ** 2).sum(axis=-1).mean(axis=1).T
    np.testing.assert_allclose(e, direct, rtol=1e-9, atol=1e-12 * direct.max())


@pytest.mark.parametrize("block", [1, 5])
def test_vertex_residuals_in_frame_blocks_equal_the_direct_sum(quadruped, monkeypatch, block):
    """Frames are taken in blocks when the rows would be large: 12 frames in blocks of 1 and of
    5 (5 + 5 + 2) give every vertex's residual, each frame counted once."""
    X, F = quadruped.frames, quadruped.faces
    g = nearrigid.dual_graph(X[0], F)
    en = RigidEnergy(X, F, g, np.zeros(g.n_edges))
    L = quadruped.face_parts
    R, t = en.fit(L, int(L.max()) + 1)
    t = t + 0.01 * np.random.default_rng(2).standard_normal(t.shape)
    v = np.arange(0, X.shape[1], 5)
    monkeypatch.setattr(moments_module, "BLOCK_VALUES", 12 * len(v) * block)
    e = en.vertex_residuals(v, R, t)
    pred = np.einsum("ktab,vb->ktva", R, X[0, v]) + t[:, :, None, :]
    direct = ((pred - X[None, :, v]) ** 2).sum(axis=-1).mean(axis=1).T
    np.testing.assert_allclose(e, direct, rtol=1e-9, atol=1e-12 * direct.max())


def test_energy_is_the_data_term_plus_the_weighted_cut_length(quadruped):
    """With D = 0 (c_ij = 1) the boundary term is ``lambda`` times the cut length over
    sqrt(area); with D = avg(D) on the cut edges it is cheaper by the Eq. 8 style factor."""
    X, F = quadruped.frames, quadruped.faces
    g = nearrigid.dual_graph(X[0], F)
    L = quadruped.face_parts
    cut = L[g.pairs[:, 0]] != L[g.pairs[:, 1]]
    expected = 0.5 * g.edge_length[cut].sum() / np.sqrt(g.face_area.sum())
    en = RigidEnergy(X, F, g, np.zeros(g.n_edges), lam=0.5)
    _, _, sq = en.fit(L, int(L.max()) + 1, residuals=True)
    data = en.data_total(sq)
    assert data > 0
    np.testing.assert_allclose(en.energy(L), data + expected, rtol=1e-9)
    np.testing.assert_allclose(en.energy(L, n_parts=int(L.max()) + 3), data + expected, rtol=1e-9)  # empty parts cost nothing
    # D_ij = avg(D) on every cut edge, 0 elsewhere: c = (1 - alpha) + alpha / 2 there.
    D = np.where(cut, 1.0, 0.0)
    half = RigidEnergy(X, F, g, D, lam=0.5, deformation_weight=0.5)
    from nearrigid.paper.dual_graph import robust_mean

    c = 0.5 + 0.5 * robust_mean(D) / (robust_mean(D) + 1.0)
    np.testing.assert_allclose(half.energy(L), data + c * expected, rtol=1e-9)


def test_weighted_fit_residuals_match_direct_sum(quadruped):
    X, F = quadruped.frames, quadruped.faces
    rng = np.random.default_rng(1)
    n = X.shape[1]
    part = rng.integers(0, 3, 2 * n)
    vertex = np.concatenate([np.arange(n), np.arange(n)])
    w = rng.uniform(0.1, 2.0, 2 * n)
    R, t, sq = fit_weighted_rigid_motions(X, part, vertex, w, 3, residuals=True)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-10)
    pred = np.einsum("ktab,pb->ktpa", R, X[0, vertex])[part, :, np.arange(2 * n)] + t[part]  # (P, T, 3)
    direct = np.bincount(part, weights=w * ((pred - np.swapaxes(X[:, vertex], 0, 1)) ** 2).sum(axis=(1, 2)), minlength=3)
    np.testing.assert_allclose(sq, direct, rtol=1e-8)
    # The fit is the weighted optimum: moving the translation raises every part's residual.
    R2, t2 = R, t + 1e-3
    pred2 = np.einsum("ktab,pb->ktpa", R2, X[0, vertex])[part, :, np.arange(2 * n)] + t2[part]
    worse = np.bincount(part, weights=w * ((pred2 - np.swapaxes(X[:, vertex], 0, 1)) ** 2).sum(axis=(1, 2)), minlength=3)
    assert np.all(worse > sq)


def test_energy_never_rises_and_parts_stay_connected(quadruped):
    X, F = quadruped.frames, quadruped.faces
    g = nearrigid.dual_graph(X[0], F)
    truth = quadruped.face_parts
    # Start from the truth with a band of faces around every joint handed to a neighbour.
    start = grown(g, truth, 4)
    assert nearrigid.adjusted_rand_index(start, truth) < 0.9
    D = nearrigid.deformation_distance(X, F, g)
    r = refine(X, F, start, graph=g, D=D)
    assert len(r.energy) >= 3
    assert np.all(np.diff(r.energy) <= 1e-9 * r.energy[0])
    assert r.energy[-1] < 0.9 * r.energy[0]
    n_pieces, _ = g.label_components(r.labels)
    assert n_pieces == r.n_parts == int(start.max()) + 1
    # The energy's optimum is not the generator's labels exactly (the seams' faces are split by
    # majority vote and the boundary term prefers short cuts): near them, far from the start.
    assert nearrigid.adjusted_rand_index(r.labels, truth) > 0.93
    assert _area_agreement(g.face_area, r.labels, truth) > 0.96


def test_misplaced_boundary_moves_to_the_joint(bend):
    X, F = bend.frames, bend.faces
    start = _misplaced(bend, 0.4)  # the joint is at x = 0; the bar is 2 long
    area = nearrigid.dual_graph(X[0], F).face_area
    assert _area_agreement(area, start, bend.face_parts) < 0.85
    r = refine(X, F, start)
    assert _area_agreement(area, r.labels, bend.face_parts) > 0.97
    err = nearrigid.rigidity_error(X, F, r.labels).overall
    assert err <= 1.05 * nearrigid.rigidity_error(X, F, bend.face_parts).overall + 1e-6  # the known parts: exactly rigid



def test_optimum_stays_put_under_midpoint_subdivision(bend):
    X, F = bend.frames, bend.faces
    start = _misplaced(bend, 0.35)
    g = nearrigid.dual_graph(X[0], F)
    coarse = refine(X, F, start, graph=g)
    Xs, Fs, _ = subdivide(X, F)
    parent = np.repeat(np.arange(len(F)), 4)
    gs = nearrigid.dual_graph(Xs[0], Fs)
    fine = refine(Xs, Fs, start[parent], graph=gs)
    assert _area_agreement(gs.face_area, fine.labels, coarse.labels[parent]) > 0.97
    # The energy is an area integral plus a length integral: the same labels score alike (away
    # from the cut: faces straddling the bend cost less when they are smaller).
    e_coarse = RigidEnergy(X, F, g, np.zeros(g.n_edges)).energy(start)
    e_fine = RigidEnergy(Xs, Fs, gs, np.zeros(gs.n_edges)).energy(start[parent])
    np.testing.assert_allclose(e_fine, e_coarse, rtol=0.05)


@pytest.mark.parametrize("K", [4, 9, 16])
def test_exact_part_count_gives_connected_parts(quadruped, K):
    X, F = quadruped.frames, quadruped.faces
    g = nearrigid.dual_graph(X[0], F)
    start = nearrigid.segment(X, F, method="paper").labels
    res = split_merge(X, F, start, parts=K, graph=g)
    assert res.n_parts == K
    n_pieces, _ = g.label_components(res.labels)
    assert n_pieces == K
    assert [k for k, _ in res.history][-1] == K


def test_more_parts_lower_the_error(quadruped):
    X, F = quadruped.frames, quadruped.faces
    start = nearrigid.segment(X, F, method="paper").labels
    errs = [nearrigid.rigidity_error(X, F, split_merge(X, F, start, parts=K).labels).overall for K in (3, 8, 13)]
    assert errs[0] > errs[1] > errs[2]


def test_max_error_gives_the_fewest_parts_within_it(quadruped):
    X, F = quadruped.frames, quadruped.faces
    start = nearrigid.segment(X, F, method="paper").labels
    loose = split_merge(X, F, start, max_error=40.0)
    tight = split_merge(X, F, start, max_error=2.0)
    assert nearrigid.rigidity_error(X, F, tight.labels).overall <= 2.0
    assert nearrigid.rigidity_error(X, F, loose.labels).overall <= 40.0
    assert loose.n_parts < tight.n_parts


def test_unreachable_part_counts_name_the_nearest():
    a = nearrigid.two_bone_bend(n_frames=4, target_faces=400)
    X = np.concatenate([a.frames, a.frames + np.array([5.0, 0, 0])], axis=1)
    F = np.concatenate([a.faces, a.faces + a.frames.shape[1]])
    start = np.concatenate([a.face_parts, a.face_parts + 2])
    with pytest.raises(UnreachablePartCount, match="nearest reachable: 2") as info:
        split_merge(X, F, start, parts=1)
    assert info.value.nearest == 2
    with pytest.raises(UnreachablePartCount, match=f"nearest reachable: {len(F)}"):
        split_merge(X, F, start, parts=len(F) + 1)


def test_inputs_are_not_modified(bend):
    X, F = bend.frames.copy(), bend.faces.copy()
    start = _misplaced(bend, 0.4)
    keep = (X.copy(), F.copy(), start.copy())
    refine(X, F, start)
    split_merge(X, F, start, parts=3)
    nearrigid.segment(X, F, parts=3)
    for before, after in zip(keep, (X, F, start)):
        np.testing.assert_array_equal(before, after)


def test_segment_api_counts_and_methods(bend):
    X, F = bend.frames, bend.faces
    paper = nearrigid.segment(X, F, method="paper")
    np.testing.assert_array_equal(paper.labels, paper.paper_labels)
    assert paper.part_history == []
    three = nearrigid.segment(X, F, parts=3)
    assert three.n_parts == 3 and three.part_history[-1][0] == 3
    with pytest.raises(nearrigid.InputError, match="parts"):
        nearrigid.segment(X, F, parts=0)
    with pytest.raises(nearrigid.InputError, match="max_error"):
        nearrigid.segment(X, F, max_error=float("nan"))
    with pytest.raises(nearrigid.InputError, match="one of them"):
        nearrigid.segment(X, F, parts=2, max_error=1.0)



def test_expansion_is_the_best_move_by_brute_force():
    # The alpha-expansion's min cut must give the lowest energy of all the moves it may make:
    # every subset of the movable nodes switched to alpha (some nodes fixed, some already alpha).
    V, F = grid_paired(3, 2)
    g = nearrigid.dual_graph(V, F)
    rng = np.random.default_rng(4)
    checked = 0
    for trial in range(12):
        labels = rng.integers(0, 3, g.n_faces)
        active = rng.random(g.n_faces) < 0.8
        ng = expansion_module.NodeGraph(g, labels, active, rng.uniform(0.1, 1.0, g.n_edges))
        cost = rng.uniform(0.0, 2.0, (ng.n_active, 3))
        lab = ng.node_label
        for label in range(3):
            nodes = np.flatnonzero((np.arange(ng.n_nodes) < ng.n_active) & (lab != label))
            if nodes.size == 0:
                continue
            best = np.inf
            for subset in range(2 ** nodes.size):
                new = lab.copy()
                new[nodes[(subset >> np.arange(nodes.size)) & 1 == 1]] = label
                best = min(best, expansion_module._node_energy(ng, new, cost))
            got = lab.copy()
            got[expansion_module._best_expansion(ng, lab, cost, label, nodes)] = label
            np.testing.assert_allclose(expansion_module._node_energy(ng, got, cost), best, rtol=1e-12, atol=1e-12)
            checked += 1
    assert checked >= 30


@pytest.mark.parametrize("pieces", [False, True])
def test_a_move_that_cuts_a_part_in_two_is_made_connected(pieces):
    # Part 1 (x > 5) is cheap for part 0 on a stripe across it: switching the stripe to 0 lowers
    # the cost but leaves both parts in two pieces. The sweeps must not return parts in pieces.
    # With ``pieces`` a third part is already in two pieces (inside part 0, where it is cheapest):
    # the move is then made connected on the whole graph.
    V, F = grid_paired(10, 4)
    g = nearrigid.dual_graph(V, F)
    c = V[F].mean(axis=1)
    x = c[:, 0]
    labels = (x > 5).astype(np.int64)
    stripe = (x > 6) & (x < 7)
    cost = np.where(np.stack([x < 5, x > 5, np.zeros_like(x, dtype=bool)], axis=1), 0.0, 5.0)
    cost[stripe, 0] = 0.0
    cost[stripe, 1] = 5.0
    K = 2
    if pieces:
        islands = ((x > 1) & (x < 2) | (x > 3) & (x < 4)) & (c[:, 1] > 1) & (c[:, 1] < 2)
        labels[islands] = 2
        cost[islands] = [5.0, 5.0, 0.0]
        K = 3
    else:
        cost = cost[:, :2]
    ng = expansion_module.NodeGraph(g, labels, np.ones(g.n_faces, dtype=bool), np.full(g.n_edges, 0.01))
    before = expansion_module._node_energy(ng, ng.node_label, cost)
    out, moves = expansion_module.expansion(ng, ng.node_label, cost, K, 64, 3, keep_all=True)
    assert expansion_module._node_energy(ng, out, cost) <= before
    # Made connected, the stripe's move no longer pays (x in (5, 6) would switch to 0 at cost 5
    # per face, or the stripe would go back): the start stays, part 2's islands included.
    assert moves == 0
    np.testing.assert_array_equal(out, ng.node_label)
    n_pieces, _ = g.label_components(out[ng.node])
    assert n_pieces == K + pieces


def test_single_faces_that_pay_to_switch_do_switch_one_move_each():
    # One face of part 1 next to part 0 is cheaper in part 0, and one face of part 0 next to part
    # 1 cheaper in part 1: two expansions, one face each.
    V, F = grid_paired(6, 2)
    g = nearrigid.dual_graph(V, F)
    x = V[F].mean(axis=1)[:, 0]
    labels = (x > 3).astype(np.int64)
    cross = g.pairs[labels[g.pairs[:, 0]] != labels[g.pairs[:, 1]]]  # (part 0 face, part 1 face): 0 comes first
    to0, to1 = cross[0, 1], cross[-1, 0]  # one at each end of the boundary, apart
    assert not np.any((g.pairs == [min(to0, to1), max(to0, to1)]).all(axis=1))
    cost = np.where(np.stack([x < 3, x > 3], axis=1), 0.0, 5.0)
    cost[to0] = [0.0, 5.0]
    cost[to1] = [5.0, 0.0]
    ng = expansion_module.NodeGraph(g, labels, np.ones(g.n_faces, dtype=bool), np.full(g.n_edges, 0.01))
    out, moves = expansion_module.expansion(ng, ng.node_label, cost, 2, 64, 3, keep_all=True)
    want = labels.copy()
    want[[to0, to1]] = [0, 1]
    np.testing.assert_array_equal(out[ng.node], want)
    assert moves == 2


def test_candidates_of_a_one_face_part_and_of_an_empty_label():
    V, F = grid_paired(4, 2)
    g = nearrigid.dual_graph(V, F)
    labels = np.zeros(g.n_faces, dtype=np.int64)
    labels[5] = 2  # label 1 has no face
    ng = expansion_module.NodeGraph(g, labels, np.ones(g.n_faces, dtype=bool), np.ones(g.n_edges))
    cand = expansion_module._candidates(ng, ng.node_label, 3, 1)
    ring = np.sort(np.concatenate([[5], g.pairs[g.pairs[:, 0] == 5, 1], g.pairs[g.pairs[:, 1] == 5, 0]]))
    np.testing.assert_array_equal(cand[2], ring)
    assert len(cand[1]) == 0
    np.testing.assert_array_equal(cand[0], np.arange(g.n_faces))


def test_a_part_grows_at_most_one_ring_per_sweep_at_the_smallest_reach(bend):
    # reach = 0 still lets a part take the faces next to it (one ring), and no more in one sweep.
    X, F = bend.frames, bend.faces
    g = nearrigid.dual_graph(X[0], F)
    start = nearrigid.validate.compact_labels(_misplaced(bend, 0.4))  # refine numbers parts by first face
    r = refine(X, F, start, graph=g, reach=0.0, max_iterations=1, max_sweeps=1)
    assert r.moves > 0
    moved = np.flatnonzero(r.labels != start)
    assert moved.size > 0
    A = g.matrix(1.0)
    for k in np.unique(r.labels[moved]):
        near = (A @ (start == k).astype(np.float64)) > 0
        assert np.all(near[moved[r.labels[moved] == k]])
    far = refine(X, F, start, graph=g, reach=0.2, max_iterations=1, max_sweeps=1)
    assert np.count_nonzero(far.labels != start) > moved.size  # more rings, farther in one sweep
    again = refine(X, F, start, graph=g, reach=0.0, max_iterations=1, max_sweeps=3)
    assert np.count_nonzero(again.labels != start) > moved.size  # a ring per sweep, sweeps on the same fits


def test_a_mesh_without_dual_edges_keeps_its_parts_and_fits_them_exactly():
    # Two separate triangles, each moving rigidly (translations): no boundary to move, zero energy.
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 0, 0], [4, 0, 0], [3, 1, 0.0]])
    F = np.array([[0, 1, 2], [3, 4, 5]])
    shift = np.array([[[t, 0.0, 0.0]] for t in range(3)])
    X = np.stack([V + shift[t] for t in range(3)])
    X[:, 3:] += np.array([0.0, 0.5, 0.0]) * np.arange(3)[:, None, None]
    r = refine(X, F, np.array([0, 1]))
    np.testing.assert_array_equal(r.labels, [0, 1])
    assert r.moves == 0
    np.testing.assert_allclose(r.energy, [0.0], atol=1e-9)
    np.testing.assert_allclose(r.R, np.broadcast_to(np.eye(3), (2, 3, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(r.t[1, :, :2], np.stack([np.arange(3.0), 0.5 * np.arange(3)], axis=1), atol=1e-12)


@pytest.mark.parametrize("table", [True, False])
def test_face_costs_under_their_own_parts_sum_to_the_data_term(quadruped, monkeypatch, table):
    # sum_f (a_f / A) r_f(L_f) (1000 / d)^2 / 3 is the data term of the fits, on either cost path.
    if not table:
        monkeypatch.setattr(energy_module, "_MOMENT_VALUES", 0)
    X, F, L = quadruped.frames, quadruped.faces, quadruped.face_parts
    g = nearrigid.dual_graph(X[0], F)
    en = RigidEnergy(X, F, g, np.zeros(g.n_edges))
    assert (en.face_moments is not None) == table
    K = int(L.max()) + 1
    R, t, sq = en.fit(L, K, residuals=True)
    cost = en.face_costs(np.arange(len(F)), R, t)
    assert cost.shape == (len(F), K)
    np.testing.assert_allclose(cost[np.arange(len(F)), L].sum(), en.data_total(sq), rtol=1e-9)
    assert np.all(cost.min(axis=1) >= -1e-12)


def test_the_reported_energies_are_those_of_the_weights_asked_for(bend):
    X, F = bend.frames, bend.faces
    g = nearrigid.dual_graph(X[0], F)
    D = np.random.default_rng(6).gamma(1.0, 1.0, g.n_edges)
    start = nearrigid.validate.compact_labels(_misplaced(bend, 0.4))
    r = refine(X, F, start, graph=g, D=D, lam=2.0, deformation_weight=0.3)
    en = RigidEnergy(X, F, g, D, lam=2.0, deformation_weight=0.3)
    np.testing.assert_allclose(r.energy[0], en.energy(start), rtol=1e-9)
    np.testing.assert_allclose(r.energy[-1], en.energy(r.labels), rtol=1e-9)
    assert r.moves > 0 and r.energy[-1] < r.energy[0]


def test_no_active_face_leaves_the_labels_and_reports_their_energy(bend):
    X, F = bend.frames, bend.faces
    g = nearrigid.dual_graph(X[0], F)
    start = nearrigid.validate.compact_labels(_misplaced(bend, 0.4))
    r = refine(X, F, start, graph=g, active=np.zeros(len(F), dtype=bool))
    np.testing.assert_array_equal(r.labels, start)
    assert r.moves == 0
    np.testing.assert_allclose(r.energy, [RigidEnergy(X, F, g, np.zeros(g.n_edges)).energy(start)], rtol=1e-9)


def test_no_part_is_lost_even_one_the_energy_would_absorb(bend):
    # A small patch inside bone 1 moves exactly as bone 1 does: the energy is lower without its
    # boundary, but the part count stays K.
    X, F = bend.frames, bend.faces
    g = nearrigid.dual_graph(X[0], F)
    c = X[0][F].mean(axis=1)
    start = nearrigid.validate.compact_labels(bend.face_parts)
    patch = np.flatnonzero((start == start[np.argmax(c[:, 0])]) & (np.abs(c[:, 0] - 0.6) < 0.08) & (c[:, 1] > 0.15))
    assert 3 <= len(patch) < 60
    start = start.copy()
    start[patch] = 2
    assert g.label_components(start)[0] == 3
    r = refine(X, F, start, graph=g)
    assert r.n_parts == 3 and np.array_equal(np.unique(r.labels), [0, 1, 2])
    assert g.label_components(r.labels)[0] == 3


def test_the_energy_scale_is_the_reference_poses_principal_diagonal(bend):
    # A flat 10 x 4 grid, rotated and moved off the origin in every frame: its principal box is
    # 10 x 4 x 0 whatever its placement, so (1000 / d)^2 / 3 with d = sqrt(116). Later frames are
    # stretched (their boxes differ); only the reference pose counts.

    V, F = grid_paired(10, 4)
    R = random_rotation(np.random.default_rng(8))
    X = np.stack([(V * [1.0 + 0.5 * t, 1.0, 1.0]) @ R.T + [3.0, -7.0, 11.0] for t in range(3)])
    g = nearrigid.dual_graph(X[0], F)
    en = RigidEnergy(X, F, g, np.zeros(g.n_edges))
    np.testing.assert_allclose(en.scale, (1000.0 / np.sqrt(116.0)) ** 2 / 3.0, rtol=1e-9)
    np.testing.assert_allclose(en.total_area, 40.0, rtol=1e-12)


def test_a_part_grows_at_most_64_rings_per_sweep_however_large_the_reach():
    """A strip of 200 triangles (a path in the dual graph), still up to x = 90 and turning beyond:
    part 0 starts on x < 10 and a half cell, so it should grow to x = 90. With a reach of the
    whole strip one sweep moves it 63 triangles (to the last short cut edge within the 64-ring
    cap; 65 rings would reach the next one), and the full refinement gets there."""
    from scipy.sparse.csgraph import dijkstra


    V, F, cx, _ = grid(100, 1)
    X = np.repeat(V[None], 3, axis=0)
    turning = V[:, 0] > 90
    for t, a in enumerate(np.deg2rad([0.0, 20.0, 40.0])):
        d = V[turning] - [90.0, 0.5, 0.0]
        X[t, turning] = d @ np.array([[np.cos(a), np.sin(a), 0], [-np.sin(a), np.cos(a), 0], [0, 0, 1]]) + [90.0, 0.5, 0.0]
    start = (cx >= 10).astype(np.int64)
    start[len(F) // 2 + 10] = 0  # the upper triangle of cell 10: the start's cut is a diagonal
    g = nearrigid.dual_graph(V, F)
    hops = dijkstra(g.matrix(1.0), indices=np.flatnonzero(start == 0), min_only=True)
    one = refine(X, F, start, graph=g, reach=100.0, max_iterations=1, max_sweeps=1)
    moved = np.flatnonzero(one.labels != start)
    assert np.all(one.labels[moved] == 0)
    assert moved.size == 63 and hops[moved].max() == 63
    full = refine(X, F, start, graph=g, reach=100.0)
    np.testing.assert_array_equal(full.labels, (cx >= 90).astype(np.int64))



@pytest.mark.parametrize("corner_part", [False, True])
def test_a_sweep_goes_on_past_parts_that_cannot_or_need_not_move(corner_part):
    """Three mesh components, parts taken largest first: part 0 alone on a still 10 x 10 grid (no
    face it could take; or, with ``corner_part``, a part 5 on one corner cell that part 0 would
    swallow whole, a move refused since no part may be lost), parts 1 and 2 on a 20 x 2 grid
    already cut at its joint (nothing to gain), and the smallest, parts 3 and 4 on a 10 x 1 strip
    turning past x = 5 but cut at x = 2. The sweep still reaches parts 3 and 4: their cut moves
    onto x = 5, the others keep theirs."""

    degrees = [0.0, 20.0, 40.0]
    VA, FA, _, _ = grid(10, 10)
    VB, FB, bx, _ = grid(20, 2)
    VC, FC, cx, _ = grid(10, 1)
    X = np.concatenate([np.repeat(VA[None], 3, axis=0), turning(VB, 10.0, degrees) + [0.0, 50.0, 0.0],
                        turning(VC, 5.0, degrees) + [0.0, 100.0, 0.0]], axis=1)
    F = np.vstack([FA, FB + len(VA), FC + len(VA) + len(VB)])
    start = np.concatenate([np.zeros(len(FA), dtype=np.int64), np.where(bx < 10, 1, 2), np.where(cx < 2, 3, 4)])
    if corner_part:
        start[[0, len(FA) // 2]] = 5  # both triangles of cell (0, 0)
    start = nearrigid.validate.compact_labels(start)  # refine numbers parts by first face
    left, right = start[len(FA) + len(FB) + np.flatnonzero(cx == 0)[0]], start[-1]
    r = refine(X, F, start)
    expected = np.concatenate([start[:len(FA) + len(FB)], np.where(cx < 5, left, right)])
    np.testing.assert_array_equal(r.labels, expected)


def test_a_part_on_two_mesh_components_keeps_the_part_count():
    """Part 1 covers a 10 x 2 grid's right side (turning past x = 5, cut at x = 3) and a still
    2 x 2 grid of its own. A move that needs the islands merged would hand that second grid a
    fresh label (an orphaned component): refused, so the result keeps exactly the two parts,
    the small grid in part 1, and the energy never rises."""

    degrees = [0.0, 20.0, 40.0]
    VX, FX, cx, _ = grid(10, 2)
    VY, FY, _, _ = grid(2, 2)
    X = np.concatenate([turning(VX, 5.0, degrees), np.repeat(VY[None], 3, axis=0) + [0.0, 50.0, 0.0]], axis=1)
    F = np.vstack([FX, FY + len(VX)])
    start = np.concatenate([np.where(cx < 3, 0, 1), np.ones(len(FY), dtype=np.int64)])
    r = refine(X, F, start)
    np.testing.assert_array_equal(np.unique(r.labels), [0, 1])
    assert np.all(r.labels[len(FX):] == 1)
    assert np.all(np.diff(r.energy) <= 0)


def _cells(F, ny):
    """Cell ``(i, j)`` of every face of a :func:`_grid` with ``ny`` rows (``i`` along x), from the face numbering."""
    cell = np.arange(len(F)) // 2
    return cell // ny, cell % ny


def test_one_sweep_expands_the_parts_largest_area_first():
    """Three parts on a 7 x 2 grid with columns of widths 3, 3 | 1 | 0.5 x 4: part 0 (area 12,
    8 faces), part 2 (the middle column, area 2, 4 faces) and part 1 (area 4, 16 faces). The top
    cell of the middle column costs nothing under parts 0 and 1 and is dear under its own part:
    whichever of 0 and 1 expands first takes it, and the other then has nothing to gain. Taken
    largest area first, part 0 gets it (part 1 first if the order were by face count, or smallest
    first). With no boundary term the two outcomes have exactly the same energy: the order
    decides, and it is the documented one."""
    V, F = grid_paired(7, 2)
    xs = np.array([0.0, 3.0, 6.0, 7.0, 7.5, 8.0, 8.5, 9.0])
    V[:, 0] = xs[V[:, 0].astype(np.int64)]
    g = nearrigid.dual_graph(V, F)
    i, j = _cells(F, 2)
    labels = np.where(i < 2, 0, np.where(i == 2, 2, 1))
    area = np.bincount(labels, weights=g.face_area)
    np.testing.assert_allclose(area, [12.0, 4.0, 2.0], rtol=1e-12)
    assert np.bincount(labels).tolist() == [8, 16, 4]
    top = (i == 2) & (j == 1)
    cost = np.where(labels[:, None] == np.arange(3), 0.0, 5.0)
    cost[top] = [0.0, 0.0, 5.0]
    ng = expansion_module.NodeGraph(g, labels, np.ones(g.n_faces, dtype=bool), np.zeros(g.n_edges))
    out, moves = expansion_module.expansion(ng, ng.node_label, cost, 3, 64, 3, keep_all=True)
    want = np.where(top, 0, labels)
    np.testing.assert_array_equal(out[ng.node], want)
    assert moves == 1


def test_a_move_that_would_hand_a_fixed_patch_to_a_neighbour_is_refused_and_the_sweep_goes_on():
    """A 19 x 1 strip (a path of faces): part 0 on cells 0-6, its cell 6 fixed (outside the band),
    part 1 on cells 7-11, parts 2 and 3 on cells 12-14 and 15-18. Cell 5, between part 0's fixed
    cell and the rest of it, is cheap for part 1: part 1's expansion takes it, and made connected
    the move leaves cell 5 in part 0 and hands the fixed cell 6 to part 1 (its boundary with part
    1 weighs most, so the energy would fall). Fixed faces keep their part: the move is refused,
    and the sweep goes on to part 3, which takes the misplaced cell 15 of part 2."""
    V, F = grid_paired(19, 1)
    g = nearrigid.dual_graph(V, F)
    i, _ = _cells(F, 1)
    labels = np.select([i < 7, i < 12, i < 15], [0, 1, 3], 2)
    active = i != 6
    cost_of = np.where(labels[:, None] == np.arange(4), 0.0, 5.0)
    cost_of[i == 5] = [5.0, 0.0, 5.0, 5.0]
    cost_of[i == 15] = [5.0, 5.0, 5.0, 0.0]
    weight = np.full(g.n_edges, 0.01)
    li, lj = i[g.pairs[:, 0]], i[g.pairs[:, 1]]
    weight[(np.minimum(li, lj) == 6) & (np.maximum(li, lj) == 7)] = 1.0
    ng = expansion_module.NodeGraph(g, labels, active, weight)
    assert ng.n_active == len(F) - 2 and ng.n_nodes == ng.n_active + 1  # the fixed cell is one node
    cost = cost_of[ng.active_faces]
    out, moves = expansion_module.expansion(ng, ng.node_label, cost, 4, 64, 3, keep_all=True)
    want = np.where(i == 15, 3, labels)
    np.testing.assert_array_equal(out[ng.node], want)
    assert moves == 1


def _part_in_pieces():
    """A 10 x 5 grid: part 0 on x < 5, part 1 on x > 5, part 2 two islands inside part 0 (cells
    (1, 1) and (2, 1), and cell (1, 3)): ``(graph, i, j, labels, big island, small island)``."""
    V, F = grid_paired(10, 5)
    i, j = _cells(F, 5)
    labels = (i >= 5).astype(np.int64)
    big = (i >= 1) & (i <= 2) & (j == 1)
    small = (i == 1) & (j == 3)
    labels[big | small] = 2
    return nearrigid.dual_graph(V, F), i, j, labels, big, small


def test_a_part_in_pieces_is_made_connected_with_the_first_move_that_needs_its_islands_merged():
    """A 10 x 5 grid: part 0 on x < 5, part 1 on x > 5, and part 2 two islands inside part 0 (two
    cells and one cell). Part 0 gains on a hook of part 1 next to it (cells of column 5 below the
    top, and of column 6 in the top two rows); the top cell of column 5, cut off from part 1 by it,
    costs a little more in part 0, so the expansion leaves it and the move must be made connected.
    Part 2 is in pieces, so the islands are merged on the whole mesh: the corner cell joins part
    0, and so does part 2's smaller island (it costs a little more there too, still a gain)."""
    g, i, j, labels, big, small = _part_in_pieces()
    hook = ((i == 5) & (j < 4)) | ((i == 6) & (j >= 3))
    corner = (i == 5) & (j == 4)
    cost = np.where(labels[:, None] == np.arange(3), 0.0, 5.0)
    cost[hook] = [0.0, 5.0, 5.0]
    cost[corner] = [1.0, 0.0, 5.0]
    cost[big | small] = [0.5, 5.0, 0.0]
    assert g.label_components(labels)[0] == 4
    ng = expansion_module.NodeGraph(g, labels, np.ones(g.n_faces, dtype=bool), np.full(g.n_edges, 0.01))
    before = expansion_module._node_energy(ng, ng.node_label, cost)
    out, moves = expansion_module.expansion(ng, ng.node_label, cost, 3, 64, 3, keep_all=True)
    want = labels.copy()
    want[hook | corner | small] = 0
    np.testing.assert_array_equal(out[ng.node], want)
    assert moves == 1
    assert g.label_components(out[ng.node])[0] == 3
    assert expansion_module._node_energy(ng, out, cost) < before


@pytest.mark.parametrize("scale", [1e6, 0.0])
def test_a_move_is_taken_only_if_it_gains_more_than_the_relative_round_off_guard(scale):
    """``REFINE_RTOL * max(|E|, 1)``: one face of part 1 is cheaper in part 0 by ``gain``. At
    ``|E|`` about 1e6 (one face of part 0 costing that much anywhere) the guard is 1e-6: a gain of
    1e-9 is not taken, 2e-6 is. At ``|E| < 1`` the guard is 1e-12 itself: 1.5e-12 is taken,
    0.5e-12 is not."""
    from nearrigid.constants import REFINE_RTOL

    V, F = grid_paired(4, 1)
    g = nearrigid.dual_graph(V, F)
    i, _ = _cells(F, 1)
    labels = (i >= 2).astype(np.int64)
    cross = g.pairs[labels[g.pairs[:, 0]] != labels[g.pairs[:, 1]]]
    assert len(cross) == 1
    f = cross[0, 1] if labels[cross[0, 1]] == 1 else cross[0, 0]
    guard = REFINE_RTOL * max(scale, 1.0)
    below, above = (1e-3, 2.0) if scale > 1 else (0.5, 1.5)
    for gain, taken in ((below * guard, False), (above * guard, True)):
        cost = np.where(labels[:, None] == np.arange(2), 0.0, 5.0)
        cost[f] = [0.25 - gain, 0.25]
        cost[0] = [scale, 2.0 * scale + 5.0]
        ng = expansion_module.NodeGraph(g, labels, np.ones(g.n_faces, dtype=bool), np.zeros(g.n_edges))
        out, moves = expansion_module.expansion(ng, ng.node_label, cost, 2, 64, 3, keep_all=True)
        want = labels.copy()
        if taken:
            want[f] = 0
        np.testing.assert_array_equal(out[ng.node], want, err_msg=f"gain {gain:.3g} at |E| {scale:.3g}")
        assert moves == int(taken)


def test_a_move_that_keeps_its_parts_connected_leaves_a_part_in_pieces_alone():
    """The grid of the test above: part 2 two islands inside part 0, and one cell of part 1 next
    to part 0 cheaper in part 0. Taking it leaves parts 0 and 1 connected, so nothing is merged:
    the move is made as it is, and part 2 keeps both islands (merging them would even gain)."""
    g, i, j, labels, big, small = _part_in_pieces()
    cell = (i == 5) & (j == 2)
    cost = np.where(labels[:, None] == np.arange(3), 0.0, 5.0)
    cost[cell] = [0.0, 5.0, 5.0]
    cost[big | small] = [0.5, 5.0, 0.0]
    ng = expansion_module.NodeGraph(g, labels, np.ones(g.n_faces, dtype=bool), np.full(g.n_edges, 0.01))
    out, moves = expansion_module.expansion(ng, ng.node_label, cost, 3, 64, 3, keep_all=True)
    np.testing.assert_array_equal(out[ng.node], np.where(cell, 0, labels))
    assert moves == 1
    assert g.label_components(out[ng.node])[0] == 4


def _refine_with_ticks(X, F, labels, **options):
    calls = []
    r = refine(X, F, labels, progress=lambda i, n: calls.append((i, n)), **options)
    return r, calls


def test_progress_ticks_after_the_starting_fit_and_every_round_up_to_max_iterations(bend):
    X, F = bend.frames, bend.faces
    # One sweep of one ring per round: the boundary 0.4 off the joint needs more rounds than the three allowed.
    r, calls = _refine_with_ticks(X, F, _misplaced(bend, 0.4), max_iterations=3, max_sweeps=1, reach=1e-6)
    assert len(r.energy) == 4 and r.moves >= 3
    assert calls == [(0, 4), (1, 4), (2, 4), (3, 4), (4, 4)]


def test_progress_ends_at_n_of_n_when_the_rounds_stop_early(bend):
    X, F = bend.frames, bend.faces
    r, calls = _refine_with_ticks(X, F, _misplaced(bend, 0.4), max_iterations=40)
    k = len(r.energy)  # the starting fit and the rounds that moved a boundary
    assert 2 <= k < 40
    assert calls == [(i, 41) for i in range(k + 1)] + [(41, 41)]
    # No face may move: not even the one round allowed.
    _, calls = _refine_with_ticks(X, F, _misplaced(bend, 0.4), max_iterations=1, active=np.zeros(len(F), dtype=bool))
    assert calls == [(0, 2), (1, 2), (2, 2)]


def test_a_given_energy_is_refined_with_its_own_weights(bend):
    X, F = bend.frames, bend.faces
    g = nearrigid.dual_graph(X[0], F)
    D = np.random.default_rng(6).gamma(1.0, 1.0, g.n_edges)
    start = nearrigid.validate.compact_labels(_misplaced(bend, 0.4))
    en = RigidEnergy(X, F, g, D, lam=2.0, deformation_weight=0.3)
    got = refine(X, F, start, graph=g, D=D, energy=en, max_iterations=2)
    want = refine(X, F, start, graph=g, D=D, lam=2.0, deformation_weight=0.3, max_iterations=2)
    np.testing.assert_array_equal(got.labels, want.labels)
    np.testing.assert_allclose(got.energy, want.energy, rtol=1e-12)


def test_active_faces_given_as_zeros_and_ones_are_the_boolean_mask(bend):
    X, F = bend.frames, bend.faces
    start = nearrigid.validate.compact_labels(_misplaced(bend, 0.4))
    band = np.abs(X[0][F].mean(axis=1)[:, 0] - 0.2) < 0.5  # the joint, the misplaced cut and faces on both sides
    want = refine(X, F, start, active=band, max_iterations=2)
    assert want.moves > 0 and not band.all()
    np.testing.assert_array_equal(want.labels[~band], start[~band])
    got = refine(X, F, start, active=band.astype(np.int64), max_iterations=2)
    np.testing.assert_array_equal(got.labels, want.labels)
    np.testing.assert_allclose(got.energy, want.energy, rtol=1e-12)


@pytest.mark.parametrize("iterations", [1, 2, 4])
def test_refined_labels_are_the_refinements_labels_without_its_last_fit(quadruped, monkeypatch, iterations):
    from nearrigid.refinement import refine as refine_module
    from nearrigid.refinement.search_energy import SearchEnergy

    X, F = quadruped.frames, quadruped.faces
    g = nearrigid.dual_graph(X[0], F)
    start = grown(g, quadruped.face_parts, 3)
    band = np.isin(start, [0, 1])  # some parts and their faces only, as the search settles them
    for active in (None, band):
        en = SearchEnergy(X, F, g, np.zeros(g.n_edges))
        want = refine(X, F, start, graph=g, energy=en, max_iterations=iterations, active=active)
        assert want.moves > 0
        fits = []
        real = refine_module.ActiveMoments.fit
        monkeypatch.setattr(refine_module.ActiveMoments, "fit", lambda self, lab: fits.append(1) or real(self, lab))
        got = refine_module.refined_labels(X, F, start, graph=g, energy=en, max_iterations=iterations, active=active)
        monkeypatch.undo()
        np.testing.assert_array_equal(got, want.labels)
        # One fit fewer than the refinement's (its energies are one per fit): the start and all rounds but the last.
        assert len(fits) == min(len(want.energy), iterations)
