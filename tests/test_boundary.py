"""Sec. 3.4 min-cut boundary smoothing, measured against the known joints of synthetic parts."""

from __future__ import annotations

import numpy as np
import pytest

from nearrigid import dual_graph, segment
from nearrigid.paper.segment import SegmentParams
from nearrigid.testing.synthetic import articulated_animation
from helpers import grid


def _placement(anim, labels):
    """Cut-edge midpoints (rest pose) against the analytic joint planes of a bar skeleton.

    Returns the length-weighted mean and the largest distance of the cut edges to the nearest
    joint plane, the mean over joints of the cut's (length-weighted) spread along the bone axis,
    and the cut length, all in mean edge lengths. The bars lie along x, so the plane of joint
    ``b`` is ``x = part_joints[b, 0]``.
    """
    g = dual_graph(anim.frames[0], anim.faces)
    i, j = g.pairs.T
    cut = labels[i] != labels[j]
    x = anim.frames[0][g.edge_vertices[cut], 0].mean(axis=1)
    w = g.edge_length[cut]
    planes = anim.part_joints[1:, 0]
    gap = np.abs(x[:, None] - planes[None, :])
    nearest, d = gap.argmin(axis=1), gap.min(axis=1)
    spread = []
    for b in np.unique(nearest):
        on = nearest == b
        centre = np.average(x[on], weights=w[on])
        spread.append(np.sqrt(np.average((x[on] - centre) ** 2, weights=w[on])))
    edge = g.edge_length.mean()
    return np.average(d, weights=w) / edge, d.max() / edge, np.mean(spread) / edge, w.sum() / edge


@pytest.mark.parametrize("shape, blend", [("chain", 0.0), ("chain", 0.15), ("two_bone", 0.15)])
def test_smoothing_moves_the_cut_onto_the_analytic_joint_planes(shape, blend):
    """Measured (12 frames, ~3000 faces, seed 0), in mean edge lengths: the smoothed cut lies
    0.00-0.05 from the joint planes (largest 0.08) with no spread along the bone, one ring per
    joint; the clustering's cut before smoothing 0.28-0.61 (largest 0.9-1.2), spread 0.2-0.4,
    and 1.2-1.4 times as long. (The majority-vote face parts' own boundary is a staircase 0.45
    edges off the plane: the generator's exact joint is the plane, not that staircase.)
    """
    anim = articulated_animation(shape, n_frames=12, target_faces=3000, blend=blend, n_bones=4)
    # The paper's Sec. 3.4 itself: the refinement after it would move both boundaries.
    smooth = segment(anim.frames, anim.faces, SegmentParams(smooth=True), method="paper")
    rough = segment(anim.frames, anim.faces, SegmentParams(smooth=False), method="paper")
    assert smooth.labels.max() == rough.labels.max() == anim.face_parts.max()
    mean_s, max_s, spread_s, cut_s = _placement(anim, smooth.labels)
    mean_r, max_r, spread_r, cut_r = _placement(anim, rough.labels)
    assert mean_s <= 0.15 and max_s <= 0.25 and spread_s <= 0.05
    assert mean_r >= 0.25 and mean_r >= 3.0 * mean_s
    assert spread_r >= 0.15 and max_r >= 0.7
    assert cut_r >= 1.1 * cut_s


def _chain_cut(cap):
    from nearrigid.paper.boundary import _min_cut

    n = len(cap) + 1
    a = np.arange(n - 1)
    return _min_cut(n, a, a + 1, np.asarray(cap, dtype=np.float64), 0, n - 1)


def test_min_cut_of_a_chain_is_its_weakest_edge_at_any_capacity_scale():
    # Capacities are rescaled to integers before scipy's maximum_flow: the largest one maps to
    # MAXFLOW_CAPACITY_SCALE, whatever the units.
    for s in (1e-6, 1.0, 1e6):
        np.testing.assert_array_equal(_chain_cut(s * np.array([3.0, 2.0, 1.0])), [True, True, True, False])
        np.testing.assert_array_equal(_chain_cut(s * np.array([1.0, 2.0, 3.0])), [True, False, False, False])


def test_min_cut_keeps_capacities_that_round_to_zero_cheapest():
    # 2.5e-5 of the largest rounds to 2 units, 1e-9 to 0, kept at 1 (not 0: an edge must stay an edge).
    np.testing.assert_array_equal(_chain_cut([1.0, 2.5e-5, 1e-9]), [True, True, True, False])


def test_a_band_cut_moves_a_shifted_cut_back_onto_the_joint_plane():
    """A two-bone bend cut 0.2 (2.7 mean edges) beside its joint: a band wider than the shift
    puts the cut on the joint plane ``x = 0`` exactly; a narrower band cannot reach it, and
    fixed faces between the cut and the joint hold it where it is."""
    from nearrigid import cut_capacities, smooth_boundaries
    from nearrigid.paper.dual_graph import deformation_distance

    def refine_boundaries(frames, faces, labels, alpha, width, fixed=None, progress=None):
        # Sec. 3.4 after propagation, as the pipeline's paper method runs it on the original mesh.
        graph = dual_graph(frames[0], faces)
        D = deformation_distance(frames, faces, graph, progress=progress)
        return smooth_boundaries(graph, labels, cut_capacities(graph, D, alpha), width, fixed=fixed), graph, D

    anim = articulated_animation("two_bone", n_frames=8, target_faces=1500)
    g = dual_graph(anim.frames[0], anim.faces)
    x = g.centroids[:, 0]
    assert anim.part_joints[1, 0] == 0.0
    labels = (x > 0.2).astype(np.int64)
    before = labels.copy()
    mean, _, _, _ = _placement(anim, labels)
    assert mean > 2.5
    calls = []
    new, graph, D = refine_boundaries(anim.frames, anim.faces, labels, 0.5, 0.4, progress=lambda t, T: calls.append((t, T)))
    np.testing.assert_array_equal(labels, before)  # input untouched
    mean, largest, spread, _ = _placement(anim, new)
    assert mean < 1e-9 and largest < 1e-9 and spread < 1e-9
    np.testing.assert_array_equal(new, (x > 0.0).astype(np.int64))
    # The fine mesh's own dual graph and Eq. 4, one progress call per frame.
    np.testing.assert_array_equal(graph.pairs, g.pairs)
    np.testing.assert_allclose(D, deformation_distance(anim.frames, anim.faces, g), rtol=1e-12, atol=0)
    assert calls == [(t, 8) for t in range(1, 9)]
    narrow, _, _ = refine_boundaries(anim.frames, anim.faces, labels, 0.5, 0.1)
    np.testing.assert_array_equal(narrow, labels)
    held = np.flatnonzero((x > 0.0) & (x < 0.2))
    pinned, _, _ = refine_boundaries(anim.frames, anim.faces, labels, 0.5, 0.4, fixed=held)
    np.testing.assert_array_equal(pinned, labels)


def test_cut_capacities_follow_eq8_with_the_given_or_the_robust_scale():
    from nearrigid import cut_capacities
    from nearrigid.paper.dual_graph import robust_mean

    anim = articulated_animation("two_bone", n_frames=3, target_faces=400)
    g = dual_graph(anim.frames[0], anim.faces)
    D = np.random.default_rng(5).uniform(0.0, 3.0, g.n_edges)
    edge = g.edge_length / g.edge_length.mean()
    for scale in (None, 0.25):
        s = robust_mean(D) if scale is None else scale
        expected = 0.3 * s / (s + D) + 0.7 * edge
        np.testing.assert_allclose(cut_capacities(g, D, 0.3, scale), expected, rtol=1e-12)
    assert abs(robust_mean(D) - 1.0) > 0.1 and abs(robust_mean(D) - 0.25) > 0.1  # the two scales differ


@pytest.mark.parametrize("small_label", [0, 1])
def test_a_part_inside_the_band_is_left_alone(small_label):
    """A part no wider than the band has no face outside it to tie to its side of the cut:
    there is no cut to make, and the part keeps its faces (either label order)."""
    from nearrigid import cut_capacities, smooth_boundaries

    anim = articulated_animation("two_bone", n_frames=4, target_faces=600)
    g = dual_graph(anim.frames[0], anim.faces)
    end = g.centroids[:, 0] > 0.85
    labels = np.where(end, small_label, 1 - small_label).astype(np.int64)
    cap = cut_capacities(g, np.zeros(g.n_edges), 0.5)
    out = smooth_boundaries(g, labels, cap, band_width=0.5)
    np.testing.assert_array_equal(out, labels)


def _joint_strip():
    """A 30 x 4 strip of unit quads (two triangles each) labelled 0 left of x = 12, 1 right of it,
    with cheap dual edges (capacity 0.01, else 1) across the line x = 15: the minimum cut of a
    band 5 wide moves the boundary onto x = 15."""

    V, F, cx, cy = grid(30, 4)
    g = dual_graph(V, F)
    labels = np.where(cx < 12, 0, 1).astype(np.int64)
    x = V[g.edge_vertices, 0]
    cap = np.where((x[:, 0] == 15) & (x[:, 1] == 15), 0.01, 1.0)
    return V, F, cx, g, labels, cap


@pytest.mark.parametrize("order", ["as built", "outward", "inward", "random"])
def test_smoothing_does_not_depend_on_the_face_order(order):
    """The same mesh with its faces renumbered (farthest from the boundary first, nearest first,
    at random) is cut at the same place: the source and sink sides are found whichever end of a
    dual edge they are."""
    from nearrigid import smooth_boundaries
    from nearrigid.paper.dual_graph import DualGraph

    V, F, cx, g, labels, cap = _joint_strip()
    key = {"as built": np.arange(len(F)), "outward": -np.abs(g.centroids[:, 0] - 12.0),
           "inward": np.abs(g.centroids[:, 0] - 12.0), "random": np.random.default_rng(0).permutation(len(F))}[order]
    perm = np.argsort(key, kind="stable")  # new face k is old face perm[k]
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(F))
    pairs = np.sort(inv[g.pairs], axis=1)
    gp = DualGraph(pairs=pairs, edge_vertices=g.edge_vertices, edge_length=g.edge_length, geod=g.geod,
                   face_area=g.face_area[perm], centroids=g.centroids[perm])
    out = smooth_boundaries(gp, labels[perm], cap, band_width=5.0)[inv]
    np.testing.assert_array_equal(out, np.where(cx < 15, 0, 1))


@pytest.mark.parametrize("skip", ["part inside the band", "band all fixed"])
def test_a_pair_that_cannot_be_cut_does_not_stop_the_others(skip):
    """Pairs are cut one after the other: a first pair with nothing to cut (a small part at the
    far end, no face of it outside the band; or every face of its band fixed) is skipped and the
    next pair is still moved onto its cheapest cut."""
    from nearrigid import smooth_boundaries

    V, F, cx, g, labels, cap = _joint_strip()
    labels = np.where(cx == 0, 0, labels + 1)  # pair (0, 1) comes first, then (1, 2)
    fixed = np.flatnonzero(cx <= 6) if skip == "band all fixed" else None
    out = smooth_boundaries(g, labels, cap, band_width=5.0, fixed=fixed)
    np.testing.assert_array_equal(out, np.where(cx == 0, 0, np.where(cx < 15, 1, 2)))


def test_an_empty_list_of_fixed_faces_fixes_nothing():
    from nearrigid import smooth_boundaries

    V, F, cx, g, labels, cap = _joint_strip()
    for fixed in ([], np.array([], dtype=np.int64)):
        np.testing.assert_array_equal(smooth_boundaries(g, labels, cap, 5.0, fixed=fixed),
                                      smooth_boundaries(g, labels, cap, 5.0))


def test_a_band_of_a_single_free_face_is_still_cut():
    """Every face fixed but one tooth of part 0 that pokes into part 1 (one dual edge to part 0,
    two to part 1, unit capacities): its band is that one face, and the minimum cut (one edge
    against two) hands it to part 1."""
    from nearrigid import smooth_boundaries

    V, F, cx, g, labels, _ = _joint_strip()
    n0 = np.bincount(g.pairs.ravel(), minlength=len(F))
    other = np.zeros(len(F), dtype=np.int64)  # neighbours in part 1
    for col in (0, 1):
        np.add.at(other, g.pairs[:, col], labels[g.pairs[:, 1 - col]] == 1)
    # A face of part 1 on the boundary with three neighbours, one of them in part 0, becomes the tooth.
    tooth = int(np.flatnonzero((labels == 1) & (n0 == 3) & (other == 2))[0])
    labels = labels.copy()
    labels[tooth] = 0
    fixed = np.setdiff1d(np.arange(len(F)), [tooth])
    out = smooth_boundaries(g, labels, np.ones(g.n_edges), band_width=5.0, fixed=fixed)
    assert out[tooth] == 1
    np.testing.assert_array_equal(np.delete(out, tooth), np.delete(labels, tooth))


def test_fixed_faces_keep_their_label_when_the_cut_leaves_them_apart():
    """A fixed face of part 1 inside the band that the cheap cut (x = 15) hands to part 0: the cut
    leaves it alone in part 0's side, a one-face piece of part 1 beside the large one. Fixed faces
    keep their label (the feature faces anchor their parts), so the piece holding it is the one
    that stays part 1."""
    from nearrigid import smooth_boundaries

    V, F, cx, g, labels, cap = _joint_strip()
    y = g.centroids[:, 1]
    anchor = int(np.flatnonzero((cx == 12) & (y > 2) & (y < 3))[0])  # off the strip's edge: no cheap corridor
    out = smooth_boundaries(g, labels, cap, band_width=5.0, fixed=[anchor])
    assert out[anchor] == 1
    assert g.label_components(out)[0] == len(np.unique(out))  # every label one patch


def _cell(cx, cy, x, y, upper):
    """Face index of the lower (a, b, c) or upper (a, c, d) triangle of grid cell (x, y)."""
    return int(np.flatnonzero((cx == x) & (cy == y))[1 if upper else 0])


@pytest.mark.parametrize("gone", ["the boundary of the pair", "every face of the pair near it"])
def test_a_pair_an_earlier_cut_took_away_does_not_stop_the_others(gone):
    """Pairs are cut one after the other on the updated labels, so the cut of pair (0, 1) can take
    away what pair (0, 2) or (1, 2) had: here part 2 is one triangle next to the faces pair
    (0, 1) hands to part 1. The pairs after it are still cut: on a second mesh component parts
    3 and 4 (a jagged boundary, cheap dual edges across x = 4) end on x = 4 as on their own.

    - "the boundary of the pair": 0 is x < 3, 1 the rest, 2 the lower triangle of cell (2, 0);
      cheap edges across x = 2 move column 2 into part 1, so part 2 no longer touches part 0;
    - "every face of the pair near it": 0 is cells (2, 1) and (3, 1), its one fixed face the
      lower triangle of (2, 1) with cheap edges all round, 2 the lower triangle of (1, 1): 0
      keeps only its fixed face, which does not touch 2, and 2 has no edge of its own."""

    from nearrigid import smooth_boundaries

    VA, FA, cx, cy = grid(8, 3)
    VB, FB, bx, by = grid(6, 2)
    labels_b = np.where((bx < 3) | ((bx == 3) & (by == 0)), 3, 4)
    V = np.vstack([VA, VB + [0.0, 100.0, 0.0]])
    F = np.vstack([FA, FB + len(VA)])
    g = dual_graph(V, F)
    mA = len(FA)
    i, j = g.pairs.T
    x = V[g.edge_vertices, 0]
    cap = np.where((i >= mA) & (x[:, 0] == 4) & (x[:, 1] == 4), 1e-3, 1.0)
    if gone == "the boundary of the pair":
        labels_a = np.where(cx < 3, 0, 1)
        two, fixed = _cell(cx, cy, 2, 0, False), None
        cap[(i < mA) & (x[:, 0] == 2) & (x[:, 1] == 2)] = 1e-3
        expected_zero = np.flatnonzero(cx < 2)
    else:
        labels_a = np.ones(mA, dtype=np.int64)
        labels_a[np.isin(cx, [2, 3]) & (cy == 1)] = 0
        two, fixed = _cell(cx, cy, 1, 1, False), [_cell(cx, cy, 2, 1, False)]
        cap[(i == fixed[0]) | (j == fixed[0])] = 1e-3
        expected_zero = fixed
    labels_a[two] = 2
    out = smooth_boundaries(g, np.concatenate([labels_a, labels_b]), cap, 1.0, fixed=fixed)
    np.testing.assert_array_equal(np.flatnonzero(out[:mA] == 0), expected_zero)
    assert np.flatnonzero(out[:mA] == 2).tolist() == [two]
    touching = out[np.concatenate([i[j == two], j[i == two]])]
    assert 0 not in touching
    np.testing.assert_array_equal(out[mA:], np.where(bx < 4, 3, 4))
