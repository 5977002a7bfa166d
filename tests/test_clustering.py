"""Sec. 3.3: Eq. 7 averages (exact and with landmarks), the clustering, the connectivity split,
and the island and small-part merges, against distances and parts known by construction."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse.csgraph import dijkstra

from nearrigid import adjusted_rand_index, dual_graph
from nearrigid.paper.clustering import _Landmarks, cluster_faces, merge_islands, merge_small_parts
from nearrigid.paper.dual_graph import combined_weights, deformation_distance
from nearrigid.testing.synthetic import articulated_animation
from helpers import grid


@pytest.fixture(scope="module")
def bar():
    """A two-bone bar (about 400 faces) bent at x = 0, its dual graph and Eq. 5 weights."""
    anim = articulated_animation("two_bone", n_frames=6, target_faces=400)
    g = dual_graph(anim.frames[0], anim.faces)
    D = deformation_distance(anim.frames, anim.faces, g)
    W = g.matrix(combined_weights(g, D, 0.15))
    return anim, g, W


def _exact_averages(W, labels, K, area):
    full = dijkstra(W, directed=False)
    out = np.full((W.shape[0], K), np.inf)
    for k in range(K):
        on = labels == k
        if on.any():
            out[:, k] = full[:, on] @ area[on] / area[on].sum()
    return out


def test_exact_landmark_averages_are_the_area_weighted_mean_distance_to_each_partition(bar):
    anim, g, W = bar
    m = g.n_faces
    labels = anim.face_parts
    # Partition 2 is empty: no face is drawn to it.
    expected = _exact_averages(W, labels, 3, g.face_area)
    assert np.isinf(expected[:, 2]).all()
    for n in (None, m, m + 7):
        lm = _Landmarks(W, n, np.array([0]), np.zeros(m, dtype=np.int64))
        np.testing.assert_array_equal(lm.faces, np.arange(m))
        np.testing.assert_array_equal(lm.cell, np.arange(m))  # every face its own landmark
        got = lm.averages(labels, 3, g.face_area)
        np.testing.assert_allclose(got[:, :2], expected[:, :2], rtol=1e-5)  # float32 distance rows
        assert np.isinf(got[:, 2]).all()
        # Weights in any area unit give the same averages.
        np.testing.assert_allclose(lm.averages(labels, 3, g.face_area * 1e-4)[:, :2], got[:, :2], rtol=1e-5)


def test_landmark_averages_are_within_the_cell_radius_of_the_exact_ones(bar):
    anim, g, W = bar
    m = g.n_faces
    labels = anim.face_parts
    lm = _Landmarks(W, 24, np.array([3, 5]), np.zeros(m, dtype=np.int64))
    assert len(lm.faces) == 24 and {3, 5} <= set(lm.faces.tolist())
    full = dijkstra(W, directed=False)
    # The cell of a face is its nearest landmark.
    np.testing.assert_array_equal(lm.cell, np.argmin(full[lm.faces], axis=0))
    radius = full[lm.faces[lm.cell], np.arange(m)]
    got = lm.averages(labels, 2, g.face_area)
    expected = _exact_averages(W, labels, 2, g.face_area)
    for k in range(2):
        # Triangle inequality: replacing each member by its landmark moves the mean by at most
        # the members' largest distance to their landmark.
        bound = radius[labels == k].max()
        assert np.abs(got[:, k] - expected[:, k]).max() <= bound * (1 + 1e-5)
    assert np.abs(got - expected).max() > 0  # really an approximation


def _ends(g):
    x = g.centroids[:, 0]
    return int(np.argmin(x)), int(np.argmax(x)), int(np.argmin(np.abs(x)))


@pytest.mark.parametrize("n_landmarks", [None, 16])
def test_two_features_split_the_bar_at_its_joint(bar, n_landmarks):
    anim, g, W = bar
    left, right, _ = _ends(g)
    labels, info = cluster_faces(g, W, [left, right], [0, 1], n_landmarks=n_landmarks)
    assert labels[left] == 0 and labels[right] == 1
    assert adjusted_rand_index(labels, anim.face_parts) >= 0.9
    assert info["splits"] == 0 and info["iterations"][0] >= 1 and len(info["iterations"]) == 1
    assert info["landmarks"] == (g.n_faces if n_landmarks is None else n_landmarks)
    _, piece = g.label_components(labels)
    assert all(len(np.unique(piece[labels == k])) == 1 for k in (0, 1))  # one patch each


def test_a_partition_whose_features_fall_apart_is_split_one_part_per_piece(bar):
    anim, g, W = bar
    left, right, middle = _ends(g)
    # Both ends in partition 0, the middle in 1: Eq. 7 gives 0 two separate pieces.
    labels, info = cluster_faces(g, W, [left, right, middle], [0, 0, 1], n_landmarks=None)
    assert info["splits"] == 1 and len(info["iterations"]) == 2
    assert len({labels[left], labels[right], labels[middle]}) == 3
    n_pieces, _ = g.label_components(labels)
    assert n_pieces == 3 == len(np.unique(labels))
    x = g.centroids[:, 0]
    # The middle part sits around the joint, the ends keep their sides.
    assert np.all(x[labels == labels[left]] < 0) and np.all(x[labels == labels[right]] > 0)


def test_min_area_hands_a_small_partition_to_a_neighbour(bar):
    anim, g, W = bar
    left, right, middle = _ends(g)
    free, _ = cluster_faces(g, W, [left, right, middle], [0, 1, 2], n_landmarks=None)
    areas = np.bincount(free, weights=g.face_area)
    assert len(areas) == 3
    small = int(np.argmin(areas))
    merged, _ = cluster_faces(g, W, [left, right, middle], [0, 1, 2], n_landmarks=None, min_area=areas[small] * 1.01)
    assert len(np.unique(merged)) == 2 and small not in merged.tolist()
    np.testing.assert_array_equal(merged[free != small], free[free != small])


def _patch(g, centre, radius):
    return np.flatnonzero(np.linalg.norm(g.centroids - g.centroids[centre], axis=1) < radius)


def test_merge_small_parts_joins_the_neighbour_sharing_most_boundary_smallest_first(bar):
    anim, g, _ = bar
    labels = anim.face_parts.copy()
    left, right, middle = _ends(g)
    x = g.centroids[:, 0]
    inner = _patch(g, right, 0.15)  # inside part 1 only
    labels[inner] = 2
    # A ring around the bar across the joint: it touches both 0 and 1.
    ring = np.flatnonzero((x > -0.12) & (x < 0.04))
    labels[ring] = 3
    before = labels.copy()
    area = np.bincount(labels, weights=g.face_area)
    out = merge_small_parts(g, labels, min_area=max(area[2], area[3]) * 1.01)
    np.testing.assert_array_equal(labels, before)  # input untouched
    assert np.all(out[inner] == 1)
    # The ring joins the part it shares the longer boundary with.
    i, j = g.pairs.T
    shared = {k: g.edge_length[((before[i] == 3) & (before[j] == k)) | ((before[j] == 3) & (before[i] == k))].sum()
              for k in (0, 1)}
    assert np.all(out[ring] == max(shared, key=shared.get))
    keep = (before != 2) & (before != 3)
    np.testing.assert_array_equal(out[keep], before[keep])
    # Nothing below the threshold: unchanged.
    np.testing.assert_array_equal(merge_small_parts(g, anim.face_parts, min_area=1e-9), anim.face_parts)


def test_merge_islands_keeps_the_feature_piece_and_hands_strays_to_their_neighbour(bar):
    anim, g, _ = bar
    left, right, _ = _ends(g)
    labels = anim.face_parts.copy()
    island = _patch(g, right, 0.15)
    labels[island] = 0  # a stray piece of 0 inside 1
    out = merge_islands(g, labels)
    np.testing.assert_array_equal(out, anim.face_parts)  # the larger piece of 0 stays 0
    # With the island's faces kept, it is 0's main piece: the other piece of 0 becomes a stray
    # and joins its only neighbour, 1.
    kept = merge_islands(g, labels, keep=island[:1])
    assert np.all(kept[island] == 0) and np.all(np.delete(kept, island) == 1)
    # Already one patch per label: nothing moves.
    np.testing.assert_array_equal(merge_islands(g, anim.face_parts), anim.face_parts)


def test_merge_small_parts_takes_the_smallest_first(bar):
    """A tiny part inside a small one: the tiny one joins the small one first, which then has
    enough area to stay. (Largest first, the small part would join the bar and the tiny one
    after it.)"""
    anim, g, _ = bar
    _, right, _ = _ends(g)
    labels = anim.face_parts.copy()
    outer, inner = _patch(g, right, 0.25), _patch(g, right, 0.08)
    labels[outer] = 2
    labels[inner] = 3
    area = np.bincount(labels, weights=g.face_area)
    assert 0 < area[3] < area[2]
    out = merge_small_parts(g, labels, min_area=0.5 * (area[2] + area[2] + area[3]))
    assert np.all(out[outer] == 2)
    np.testing.assert_array_equal(np.delete(out, outer), np.delete(anim.face_parts, outer))


def test_merge_small_parts_threshold_is_strict_and_one_face_parts_count(bar):
    anim, g, _ = bar
    _, right, _ = _ends(g)
    labels = anim.face_parts.copy()
    labels[right] = 2  # a part of a single face
    area = np.bincount(labels, weights=g.face_area)
    # Exactly min_area is large enough: kept.
    np.testing.assert_array_equal(merge_small_parts(g, labels, min_area=area[2]), labels)
    out = merge_small_parts(g, labels, min_area=np.nextafter(area[2], np.inf))
    np.testing.assert_array_equal(out, anim.face_parts)


def _chain_graph(edge_length, face_area):
    """A DualGraph of faces in a row, 0 - 1 - 2 ..., with the given shared-edge lengths."""
    from nearrigid.paper.dual_graph import DualGraph

    n = len(face_area)
    pairs = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)
    return DualGraph(pairs=pairs, edge_vertices=pairs.copy(), edge_length=np.asarray(edge_length, dtype=float),
                     geod=np.ones(n - 1), face_area=np.asarray(face_area, dtype=float), centroids=np.zeros((n, 3)))


def test_merge_small_parts_across_a_zero_length_edge_and_by_length_not_count():
    # Face 2, a small part of its own, touches part 0 only along an edge of length 0 (a
    # degenerate sliver between them): still a neighbour, it joins 0.
    g = _chain_graph([1.0, 0.0], [1.0, 1.0, 0.01])
    np.testing.assert_array_equal(merge_small_parts(g, np.array([0, 0, 1]), min_area=0.5), [0, 0, 0])
    # Part 1 (faces 1-3) shares one edge of length 0.5 with part 0 and three edges of 0.1 with
    # part 2: the longer boundary decides, not the larger number of edges.
    from nearrigid.paper.dual_graph import DualGraph

    pairs = np.array([[0, 1], [1, 4], [2, 5], [3, 6], [1, 2], [2, 3], [4, 5], [5, 6]])
    g = DualGraph(pairs=pairs, edge_vertices=pairs.copy(), edge_length=np.array([0.5, 0.1, 0.1, 0.1, 1, 1, 1, 1.0]),
                  geod=np.ones(8), face_area=np.array([5.0, 0.1, 0.1, 0.1, 5, 5, 5]), centroids=np.zeros((7, 3)))
    labels = np.array([0, 1, 1, 1, 2, 2, 2])
    np.testing.assert_array_equal(merge_small_parts(g, labels, min_area=1.0), [0, 0, 0, 0, 2, 2, 2])


def test_a_small_part_on_its_own_component_stays():
    # Faces 0-2 are one component (parts 0 and 1), face 3 a component of its own, part 2: too
    # small, but there is nothing to join.
    g = _chain_graph([1.0, 1.0], [1.0, 1.0, 1.0])
    from nearrigid.paper.dual_graph import DualGraph

    g = DualGraph(pairs=g.pairs, edge_vertices=g.edge_vertices, edge_length=g.edge_length, geod=g.geod,
                  face_area=np.array([1.0, 1.0, 1.0, 0.01]), centroids=np.zeros((4, 3)))
    np.testing.assert_array_equal(merge_small_parts(g, np.array([0, 0, 1, 2]), min_area=0.5), [0, 0, 1, 2])


def test_the_first_eq7_pass_is_the_nearest_feature_assignment(bar, monkeypatch):
    """Sec. 3.3 starts from F_i = P_i: the first pass's average is over a partition's features,
    never below the distance to the nearest of them, so the first pass gives every face the
    partition of its nearest feature face."""
    
    from nearrigid.paper import clustering
    anim, g, W = bar
    x = g.centroids[:, 0]
    rng = np.random.default_rng(4)
    features = np.concatenate([rng.choice(np.flatnonzero(x < -0.3), 3, replace=False),
                               rng.choice(np.flatnonzero(x > 0.3), 3, replace=False)])
    part = np.array([0, 0, 0, 1, 1, 1])
    full = dijkstra(W, directed=False)
    nearest = np.stack([full[:, features[part == k]].min(axis=1) for k in (0, 1)], axis=1)
    monkeypatch.setattr(clustering, "MAX_CLUSTER_ITERATIONS", 1)  # stop after the first pass
    # Also in the plain centroid-path metric with one feature at each end: a face in the
    # middle is nearer to the mean of all faces than to either end, so an average over more
    # than the features would show.
    left, right, _ = _ends(g)
    G = g.matrix(g.geod)
    plain = dijkstra(G, directed=False, indices=[left, right]).T
    for metric, feats, parts, dist in ((W, features, part, nearest), (G, np.array([left, right]), np.array([0, 1]), plain)):
        for n_landmarks in (None, 12):
            lm = _Landmarks(metric, n_landmarks, feats, np.zeros(g.n_faces, dtype=np.int64))
            labels, iterations = clustering._assign(dist.astype(np.float32), lm, g.face_area, feats, parts, 2)
            assert iterations == 1
            np.testing.assert_array_equal(labels, np.argmin(dist, axis=1))


def test_when_every_face_is_a_feature_eq7_settles_in_one_pass(bar):
    anim, g, W = bar
    labels, info = cluster_faces(g, W, np.arange(g.n_faces), anim.face_parts, n_landmarks=None)
    np.testing.assert_array_equal(labels, anim.face_parts)
    assert info["iterations"] == [1] and info["splits"] == 0


def test_default_landmarks_and_progress(chain):
    g = dual_graph(chain.frames[0], chain.faces)
    W = g.matrix(combined_weights(g, deformation_distance(chain.frames, chain.faces, g), 0.15))
    left, right, _ = _ends(g)
    calls = []
    labels, info = cluster_faces(g, W, [left, right], [0, 1], progress=lambda i, n: calls.append((i, n)))
    assert g.n_faces > info["landmarks"] == 256  # the documented default
    # One call per landmark sampled beyond the two feature faces.
    assert calls == [(i, 256) for i in range(3, 257)]
    assert labels[left] == 0 and labels[right] == 1


def test_merge_islands_keeps_the_largest_piece_by_area_whatever_the_units():
    # Faces in a row 0 - 1 - 2 - 3 - 4; label 0 in two pieces: face 0 (area 10) and faces 3-4
    # (two faces, area 2). The larger area stays 0, not the larger face count.
    g = _chain_graph([1.0] * 4, [10.0, 1.0, 1.0, 1.0, 1.0])
    labels = np.array([0, 1, 1, 0, 0])
    np.testing.assert_array_equal(merge_islands(g, labels), [0, 1, 1, 1, 1])
    np.testing.assert_array_equal(merge_islands(g, 1 - labels), [1, 0, 0, 0, 0])  # for any label
    # A kept face wins over any area: faces 3-4 stay 0 when face 3 is kept.
    np.testing.assert_array_equal(merge_islands(g, labels, keep=[3]), [1, 1, 1, 0, 0])


def _graph(pairs, edge_length, face_area):
    from nearrigid.paper.dual_graph import DualGraph

    pairs = np.asarray(pairs)
    return DualGraph(pairs=pairs, edge_vertices=pairs.copy(), edge_length=np.asarray(edge_length, dtype=float),
                     geod=np.ones(len(pairs)), face_area=np.asarray(face_area, dtype=float),
                     centroids=np.zeros((len(face_area), 3)))


def test_merge_islands_gives_a_component_whose_pieces_all_lost_a_fresh_label():
    """Two mesh components: faces 0-3 (labels 0, 0, 1, 1) and 4-6, all label 0 but smaller than
    0's piece on the first component, and 7-8 (label 1, smaller than 1's piece there). Both
    second components lose their label's main piece: each keeps its largest piece under a fresh
    label, in component order."""
    g = _graph([[0, 1], [1, 2], [2, 3], [4, 5], [5, 6], [7, 8]], np.ones(6),
               [3.0, 3.0, 3.0, 3.0, 1.0, 1.0, 1.0, 0.5, 0.5])
    labels = np.array([0, 0, 1, 1, 0, 0, 0, 1, 1])
    np.testing.assert_array_equal(merge_islands(g, labels), [0, 0, 1, 1, 2, 2, 2, 3, 3])
    # A component with two pieces of lost labels keeps its largest piece (by area), the other
    # piece joins it.
    labels = np.array([0, 0, 1, 1, 1, 0, 0, 1, 1])
    area = [3.0, 3.0, 3.0, 3.0, 1.0, 2.0, 2.0, 0.5, 0.5]
    g = _graph(g.pairs, np.ones(6), area)
    np.testing.assert_array_equal(merge_islands(g, labels), [0, 0, 1, 1, 2, 2, 2, 3, 3])

    # The component of face 0 (numbered first) can be the one that lost its label too.
    g = _graph([[0, 1], [1, 2], [3, 4], [4, 5]], np.ones(4), [1.0, 1.0, 1.0, 3.0, 3.0, 3.0])
    np.testing.assert_array_equal(merge_islands(g, np.zeros(6, dtype=np.int64)), [1, 1, 1, 0, 0, 0])


def test_a_stray_piece_joins_the_neighbour_with_the_longest_shared_boundary():
    """Face 3 (label 0, a stray: 0's main piece is faces 0-1) touches label 1 along one edge of
    length 0.5 and label 2 along two edges of 0.2: the longer boundary wins, not the count; an
    edge of length 0 still makes a neighbour."""
    pairs = [[0, 1], [1, 2], [2, 3], [3, 4], [3, 5], [4, 5], [5, 6]]
    g = _graph(pairs, [1.0, 1.0, 0.5, 0.2, 0.2, 1.0, 1.0], [5.0, 5.0, 5.0, 0.1, 5.0, 5.0, 5.0])
    labels = np.array([0, 0, 1, 0, 2, 2, 2])
    np.testing.assert_array_equal(merge_islands(g, labels), [0, 0, 1, 1, 2, 2, 2])
    g = _graph([[0, 1], [1, 2]], [1.0, 0.0], [5.0, 5.0, 0.1])
    np.testing.assert_array_equal(merge_islands(g, np.array([0, 1, 0])), [0, 1, 1])


def test_of_two_pieces_holding_kept_faces_the_larger_by_area_stays():
    """A label in two pieces, each with a kept (feature) face: neither is a stray by the features,
    so the label keeps the larger piece by area, as without kept faces."""

    V, F, cx, cy = grid(30, 4)
    g = dual_graph(V, F)
    labels = np.where((cx < 5) | (cx >= 20), 0, 1).astype(np.int64)  # label 0: 5 columns left, 10 right
    keep = [int(np.flatnonzero(cx == 2)[0]), int(np.flatnonzero(cx == 25)[0])]
    out = merge_islands(g, labels, keep=keep)
    # The smaller piece holds the lower face numbers (faces run along x): numbering does not decide.
    np.testing.assert_array_equal(out, np.where(cx >= 20, 0, 1))


def test_every_mesh_component_gets_landmarks_and_its_own_parts(bar):
    """Two copies of the bar far apart, a feature at each end of each: with landmark averages,
    every component is split at its own joint (landmarks seeded in each component; faces another
    component cannot reach stay out of its averages)."""
    anim, _, _ = bar
    n, m = anim.frames.shape[1], len(anim.faces)
    frames = np.concatenate([anim.frames, anim.frames + np.array([0.0, 50.0, 0.0])], axis=1)
    faces = np.concatenate([anim.faces, anim.faces + n])
    g = dual_graph(frames[0], faces)
    W = g.matrix(combined_weights(g, deformation_distance(frames, faces, g), 0.15))
    x, y = g.centroids[:, 0], g.centroids[:, 1]
    first = y < 25.0
    ends = [int(np.flatnonzero(on)[np.argmin(x[on])]) for on in (first, ~first)]
    ends += [int(np.flatnonzero(on)[np.argmax(x[on])]) for on in (first, ~first)]
    labels, info = cluster_faces(g, W, ends, [0, 1, 2, 3], n_landmarks=16)
    truth = np.concatenate([anim.face_parts, anim.face_parts + 2])
    assert adjusted_rand_index(labels, truth) >= 0.9
    assert len(np.unique(labels[:m])) == 2 and len(np.unique(labels[m:])) == 2
    # Landmarks seeded in every component: each part's landmark averages stay within the cell
    # radius of the exact ones, on both copies.
    _, comp = g.components()
    lm = _Landmarks(W, 16, np.array(ends), comp)
    full = dijkstra(W, directed=False)
    radius = full[lm.faces[lm.cell], np.arange(g.n_faces)]
    got, expected = lm.averages(truth, 4, g.face_area), _exact_averages(W, truth, 4, g.face_area)
    for k in range(4):
        reach = np.isfinite(expected[:, k])
        assert reach.sum() == m  # the faces of the part's own copy
        assert np.abs(got[reach, k] - expected[reach, k]).max() <= radius[truth == k].max() * (1 + 1e-5)


def test_a_component_without_a_feature_face_leaves_the_others_alone(bar, caplog):
    """A second copy of the bar, far away and without a feature face, with only as many landmarks
    asked for as there are features: it still gets a landmark of its own, so its faces (at an
    infinite distance from every feature) cannot pull the bar's partition averages. The bar is
    split exactly as on its own, Eq. 7 settles in as many passes, the copy is one part of its own."""
    anim, g, W = bar
    n, m = anim.frames.shape[1], len(anim.faces)
    left, right, _ = _ends(g)
    alone, alone_info = cluster_faces(g, W, [left, right], [0, 1], n_landmarks=2)
    frames = np.concatenate([anim.frames, anim.frames + np.array([0.0, 50.0, 0.0])], axis=1)
    faces = np.concatenate([anim.faces, anim.faces + n])
    g2 = dual_graph(frames[0], faces)
    W2 = g2.matrix(combined_weights(g2, deformation_distance(frames, faces, g2), 0.15))
    with caplog.at_level("WARNING", logger="nearrigid.paper.clustering"):
        labels, info = cluster_faces(g2, W2, [left, right], [0, 1], n_landmarks=2)
    assert not caplog.records
    np.testing.assert_array_equal(labels[:m], alone)
    np.testing.assert_array_equal(labels[m:], np.full(m, 2))
    assert info["iterations"] == alone_info["iterations"] and info["landmarks"] == 3


@pytest.mark.parametrize("features, feature_part, rounds", [
    ([235, 269, 56, 186, 112, 133], [0, 1, 0, 1, 1, 0], 2),
    ([49, 69, 278, 56, 45, 287, 177, 118], [0, 1, 2, 2, 0, 2, 2, 0], 3),
])
def test_splits_over_several_rounds_count_every_new_part(features, feature_part, rounds):
    """Scattered features on a 12 x 12 grid (geodesic weights): partitions fall apart in one round
    and again after the re-run of Eq. 7 ("rounds" split rounds). Each split adds one partition
    per extra piece, so there are K0 + splits parts, each one connected patch holding features of
    a single initial partition."""

    V, F, _, _ = grid(12, 12)
    g = dual_graph(V, F)
    labels, info = cluster_faces(g, g.matrix(g.geod), features, feature_part, n_landmarks=None)
    assert len(info["iterations"]) == rounds + 1
    _assert_connected_parts_each_with_features_of_one_partition(g, labels, features, feature_part,
                                                                 max(feature_part) + 1 + info["splits"])


def _assert_connected_parts_each_with_features_of_one_partition(g, labels, features, feature_part, k):
    """``k`` parts (labels are not renumbered: their values may have gaps), each one connected
    patch holding features of one initial partition only."""
    parts = np.unique(labels)
    assert len(parts) == k
    n_pieces, _ = g.label_components(labels)
    assert n_pieces == k
    for lab in parts:
        assert len({p for f, p in zip(features, feature_part) if labels[f] == lab}) == 1, lab


@pytest.mark.parametrize("features, feature_part", [
    ([30, 117, 84, 73, 26, 96, 129, 232], [0, 0, 1, 0, 1, 0, 0, 2]),
    ([179, 250, 20, 143, 125], [0, 0, 0, 1, 0]),
    ([192, 151, 170, 164, 157], [1, 2, 0, 0, 2]),
])
def test_a_partition_keeps_the_piece_holding_its_features_even_when_another_is_larger(features, feature_part):
    """Scattered features on a 12 x 12 grid where Eq. 7 leaves a partition in pieces, the one
    holding its features not the largest: that piece keeps the label, the others join
    neighbours, so no part is left without features and none holds two partitions' features."""

    V, F, _, _ = grid(12, 12)
    g = dual_graph(V, F)
    labels, info = cluster_faces(g, g.matrix(g.geod), features, feature_part, n_landmarks=None)
    _assert_connected_parts_each_with_features_of_one_partition(g, labels, features, feature_part,
                                                                 max(feature_part) + 1 + info["splits"])
