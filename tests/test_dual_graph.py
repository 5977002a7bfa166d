import numpy as np

from nearrigid import combined_weights, deformation_distance, dual_graph, robust_mean
from nearrigid.paper.dual_graph import donor_faces


def _strip(n=6):
    """A flat strip of 2n triangles along x."""
    xs = np.arange(n + 1, dtype=float)
    V = np.concatenate([np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], 1), np.stack([xs, np.ones_like(xs), np.zeros_like(xs)], 1)])
    F = []
    for i in range(n):
        a, b, c, d = i, i + 1, n + 1 + i, n + 2 + i
        F += [[a, b, d], [a, d, c]]
    return V, np.array(F, dtype=np.int64)


def test_adjacency_of_a_strip():
    V, F = _strip(4)
    g = dual_graph(V, F)
    # 8 faces in a row: 7 interior diagonals/rungs are shared.
    assert g.n_edges == 7
    degree = np.bincount(g.pairs.ravel(), minlength=8)
    assert degree.max() == 2 and np.sum(degree == 1) == 2  # a path through all 8 faces
    assert g.components()[0] == 1
    assert np.all(g.geod > 0)
    np.testing.assert_allclose(g.face_area, 0.5)


def test_non_manifold_edge_links_every_pair_of_its_faces():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]])
    F = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])  # edge 0-1 shared by three faces
    g = dual_graph(V, F)
    np.testing.assert_array_equal(g.pairs, [[0, 1], [0, 2], [1, 2]])
    np.testing.assert_allclose(g.edge_length, 1.0)


def test_deformation_distance_is_zero_for_rigid_motion_and_peaks_at_a_fold():
    V, F = _strip(6)
    g = dual_graph(V, F)
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    rigid = np.stack([V, V @ R.T + 3.0])
    np.testing.assert_allclose(deformation_distance(rigid, F, g), 0.0, atol=1e-20)
    # Fold the strip about x = 3 by 90 degrees: only the two faces meeting at x = 3 differ.
    folded = V.copy()
    right = V[:, 0] > 3
    folded[right, 0] = 3.0
    folded[right, 2] = V[right, 0] - 3.0
    D = deformation_distance(np.stack([V, folded]), F, g)
    fold_edge = np.argmax(D)
    x_mid = g.centroids[g.pairs[fold_edge]].mean(axis=0)[0]
    assert abs(x_mid - 3.0) < 0.5
    assert np.sum(D > 1e-9) == 1


def test_streaming_iterator_equals_array():
    V, F = _strip(5)
    rng = np.random.default_rng(0)
    frames = np.stack([V] + [V + 0.1 * rng.normal(size=V.shape) for _ in range(4)])
    g = dual_graph(V, F)
    np.testing.assert_allclose(deformation_distance(iter(list(frames)), F, g), deformation_distance(frames, F, g), rtol=1e-12)


def test_robust_mean_ignores_a_handful_of_huge_edges_but_keeps_sharp_joints():
    rng = np.random.default_rng(0)
    d = rng.uniform(0, 1, 10000)
    with_outliers = d.copy()
    with_outliers[:20] = 1e6
    assert robust_mean(with_outliers) < 2 * robust_mean(d)
    sharp = np.zeros(3000)
    sharp[:15] = 100.0  # 0.5% of the edges carry all the deformation
    assert robust_mean(sharp) > 0.1


def test_combined_weights_are_positive_and_normalised():
    V, F = _strip(5)
    g = dual_graph(V, F)
    w = combined_weights(g, np.zeros(g.n_edges), delta=0.15)
    assert np.all(w > 0)
    np.testing.assert_allclose(w.mean(), 0.15, rtol=1e-9)


def test_degenerate_face_borrows_nearest_good_gradient():
    V, F = _strip(4)
    g = dual_graph(V, F)
    bad = np.zeros(len(F), bool)
    bad[[3, 4]] = True
    donor = donor_faces(g, bad)
    np.testing.assert_array_equal(donor[~bad], np.flatnonzero(~bad))
    assert not bad[donor].any()
    # Each bad face borrows from a face one dual edge away (both have good neighbours on a path).
    adjacent = {tuple(p) for p in g.pairs.tolist()}
    for f in (3, 4):
        assert tuple(sorted((f, int(donor[f])))) in adjacent


def test_eq4_takes_the_max_over_three_or_more_frames_hand_computed():
    """Two triangles on a hinge; the second turns about the shared edge by 0.3, 0.9, 0.5 rad.

    Each face's deformation gradient is its rotation (the first stays the identity), so
    ``||M_1 - M_2||_F^2 = ||I - R_x(theta)||_F^2 = 4 (1 - cos theta)`` and the centroids are
    ``2/3`` apart: ``D = max_t 4 (1 - cos theta_t) / (2/3) = 6 (1 - cos 0.9)`` (the middle frame,
    neither the first nor the last).
    """
    V0 = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0]])
    F = np.array([[0, 1, 2], [1, 0, 3]])
    frames = [V0]
    for theta in (0.3, 0.9, 0.5):
        X = V0.copy()
        X[3] = [0.5, -np.cos(theta), -np.sin(theta)]
        frames.append(X)
    frames = np.stack(frames)
    g = dual_graph(V0, F)
    np.testing.assert_allclose(g.geod, [2.0 / 3.0], rtol=1e-12)
    D = deformation_distance(frames, F, g)
    np.testing.assert_allclose(D, [6.0 * (1.0 - np.cos(0.9))], rtol=1e-9)
    # Frame order does not matter (a max), and streaming the frames gives the same value.
    np.testing.assert_allclose(deformation_distance(frames[[0, 3, 1, 2]], F, g), D, rtol=1e-12)
    np.testing.assert_allclose(deformation_distance(iter(frames), F, g), D, rtol=1e-12)


def test_deformation_distance_reports_progress_frame_by_frame():
    V, F = _strip()
    frames = np.stack([V, V * 1.1, V * 1.2])
    g = dual_graph(V, F)
    calls = []
    deformation_distance(frames, F, g, progress=lambda t, total: calls.append((t, total)))
    assert calls == [(1, 3), (2, 3), (3, 3)]
    calls.clear()
    deformation_distance(iter(frames), F, g, progress=lambda t, total: calls.append((t, total)))
    assert calls == [(1, None), (2, None), (3, None)]


def test_a_mesh_without_shared_edges_has_an_empty_dual_graph():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 0, 0], [6, 0, 0], [5, 1, 0.0]])
    for F in (np.array([[0, 1, 2]]), np.array([[0, 1, 2], [3, 4, 5]])):
        g = dual_graph(V, F)
        assert g.pairs.shape == (0, 2) and g.edge_vertices.shape == (0, 2)
        assert g.pairs.dtype == np.int64 and g.edge_vertices.dtype == np.int64
        assert g.edge_length.shape == (0,) and g.geod.shape == (0,)
        np.testing.assert_allclose(g.face_area, 0.5)
        assert g.matrix(1.0).shape == (len(F), len(F)) and g.components()[0] == len(F)


def test_the_dual_matrix_is_m_by_m_even_when_the_last_faces_have_no_neighbour():
    V, F = _strip(3)
    V = np.vstack([V, [[20, 0, 0], [21, 0, 0], [20, 1, 0.0]]])
    F = np.vstack([F, [[len(V) - 3, len(V) - 2, len(V) - 1]]])  # an isolated last face
    g = dual_graph(V, F)
    Wm = g.matrix(np.arange(1.0, g.n_edges + 1))
    assert Wm.shape == (len(F), len(F))
    np.testing.assert_array_equal(Wm.toarray(), Wm.toarray().T)
    np.testing.assert_array_equal(Wm[g.pairs[:, 0], g.pairs[:, 1]].A1, np.arange(1.0, g.n_edges + 1))


def test_dual_graph_geometry_is_float64_from_float32_positions():
    V, F = _strip(4)
    V = (V * np.array([1.1, 0.7, 1.0]) + 1e3).astype(np.float32)  # far from the origin: float32 round-off shows
    V[:, 2] = np.float32(1e3) + np.float32(0.3) * V[:, 0] - np.float32(300.0)
    g = dual_graph(V, F)
    ref = dual_graph(V.astype(np.float64), F)
    for name in ("edge_length", "geod", "face_area", "centroids"):
        got, want = getattr(g, name), getattr(ref, name)
        assert got.dtype == np.float64
        np.testing.assert_allclose(got, want, rtol=1e-12, err_msg=name)


def test_robust_mean_hand_computed():
    np.testing.assert_allclose(robust_mean([3.0]), 3.0)
    np.testing.assert_allclose(robust_mean(np.full(200, 0.5)), 0.5)
    assert robust_mean([]) == 1.0 and robust_mean(np.zeros(50)) == 1.0  # nothing to normalise by
    # 99 ones and one 1000: the 99th percentile interpolates to 1 + 0.01 * 999 = 10.99.
    np.testing.assert_allclose(robust_mean(np.r_[np.ones(99), 1000.0]), (99 + 10.99) / 100, rtol=1e-12)
    # A 99th percentile that is noise next to the largest value clips nothing, at any scale.
    for s in (1e-3, 1.0, 1e3):
        v = s * np.r_[np.full(999, 1e-6), 1e6]
        np.testing.assert_allclose(robust_mean(v), s * (999e-6 + 1e6) / 1000, rtol=1e-12)


def test_combined_weights_follow_eq5_hand_computed():
    V, F = _strip(3)
    g = dual_graph(V, F)
    D = np.linspace(0.0, 2.0, g.n_edges)
    for delta in (0.0, 0.15, 1.0):
        want = delta * g.geod / g.geod.mean() + (1 - delta) * D / robust_mean(D)
        np.testing.assert_allclose(combined_weights(g, D, delta), np.maximum(want, 1e-12), rtol=1e-12)
    # delta = 0 on a rigid edge would be a zero weight: floored for Dijkstra.
    assert combined_weights(g, D, 0.0)[0] == 1e-12


def test_a_degenerate_face_far_from_good_ones_borrows_from_the_nearest_good_face():
    V, F = _strip(5)  # 10 faces in a row
    g = dual_graph(V, F)
    bad = np.zeros(len(F), bool)
    bad[:4] = True  # faces 0-3: up to four dual edges from the nearest good face
    donor = donor_faces(g, bad)
    from scipy.sparse.csgraph import dijkstra

    hops = dijkstra(g.matrix(1.0), directed=False, indices=np.flatnonzero(~bad), min_only=True)
    for f in np.flatnonzero(bad):
        assert not bad[donor[f]]
        assert dijkstra(g.matrix(1.0), directed=False, indices=[f])[0, donor[f]] == hops[f]
    np.testing.assert_array_equal(donor[~bad], np.flatnonzero(~bad))


def test_int32_faces_past_65536_vertices_give_the_int64_dual_graph():
    """Edge keys ``a * n + b`` need 64 bits once ``n > 65536``: with ``n = 65538`` the edges
    (0, 65531) and (65534, 65535) have keys 65531 and 2**32 + 65531, equal modulo 2**32. Two
    faces holding them share no edge, whatever the faces' integer type."""
    n = 65538
    V = np.zeros((n, 3))
    V[[0, 1, 65531]] = [[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]
    V[[2, 65534, 65535]] = [[5.0, 0, 0], [6, 0, 0], [5, 1, 0]]
    F = np.array([[0, 65531, 1], [65534, 65535, 2]])
    for dtype in (np.int64, np.int32):
        graph = dual_graph(V, F.astype(dtype))
        assert graph.pairs.shape == (0, 2) and graph.edge_vertices.shape == (0, 2), dtype
    # and a shared edge past the int32 range is still found
    F2 = np.array([[0, 65531, 1], [65531, 0, 65535]], dtype=np.int32)
    graph = dual_graph(V, F2)
    np.testing.assert_array_equal(graph.pairs, [[0, 1]])
    np.testing.assert_array_equal(graph.edge_vertices, [[0, 65531]])


def test_a_gradient_difference_exactly_at_the_noise_floor_is_kept():
    """Eq. 4's numerators strictly below ``GRADIENT_NOISE`` are round-off and become 0; one equal
    to it is a (tiny) deformation and is divided by Geod like any other."""
    from nearrigid.constants import GRADIENT_NOISE
    from nearrigid.paper.dual_graph import finish_deformation_distance

    V, F = _strip(2)
    graph = dual_graph(V, F)
    assert len(graph.pairs) == 3
    below = np.nextafter(GRADIENT_NOISE, 0.0)
    D = finish_deformation_distance(np.array([GRADIENT_NOISE, below, 2.0]), graph)
    np.testing.assert_array_equal(D, np.array([GRADIENT_NOISE, 0.0, 2.0]) / graph.geod)


def test_a_99th_percentile_exactly_at_the_noise_bound_clips_nothing():
    """The percentile at or below 1e-9 x the largest value is noise: the plain mean is taken. One
    ulp above, the values are winsorised at it."""
    top = 1.0
    c = 1e-9 * top
    v = np.r_[np.full(995, c), np.full(5, top)]
    assert np.percentile(v, 99.0) == c
    np.testing.assert_allclose(robust_mean(v), (995 * c + 5 * top) / 1000, rtol=1e-12)
    above = np.nextafter(c, 1.0)
    v2 = np.r_[np.full(995, above), np.full(5, top)]
    np.testing.assert_allclose(robust_mean(v2), above, rtol=1e-12)


def test_a_degenerate_face_moves_with_its_donor_in_eq4():
    """A strip with a zero-area face (0, m, 1) on its end edge (m the midpoint of 0-1), the strip
    turning about x = 2 beyond it: the degenerate face takes its donor's gradient (the end face,
    at rest), so D across their dual edge is 0 and every D is finite."""
    from nearrigid.paper.dual_graph import FrameGradients

    V, F = _strip(4)
    m = len(V)
    V = np.vstack([V, [0.5, 0.0, 0.0]])
    F = np.vstack([F, [0, m, 1]])
    deg = len(F) - 1
    frames = []
    for a in np.deg2rad([0.0, 20.0, 45.0]):
        X = V.copy()
        far = X[:, 0] > 2.0
        x, z = X[far, 0] - 2.0, X[far, 2]
        X[far, 0], X[far, 2] = 2.0 + np.cos(a) * x - np.sin(a) * z, np.sin(a) * x + np.cos(a) * z
        frames.append(X)
    g = dual_graph(frames[0], F)
    bad = np.zeros(len(F), bool)
    bad[deg] = True
    donor = int(donor_faces(g, bad)[deg])
    assert donor != deg and sorted((deg, donor)) in g.pairs.tolist()
    grad = FrameGradients(frames[0], F, g)
    for X in frames[1:]:
        M = grad(X)
        np.testing.assert_array_equal(M[deg], M[donor])
        np.testing.assert_allclose(M[donor], np.eye(3), atol=1e-12)
    D = deformation_distance(np.stack(frames), F, g)
    assert np.all(np.isfinite(D)) and D.max() > 0.1
    edge = g.pairs.tolist().index(sorted((deg, donor)))
    assert D[edge] == 0.0


def test_frame_gradient_buffers_for_another_thread_give_the_same_gradients_in_their_own_arrays():
    """``FrameGradients.buffers()`` (the second streaming thread's copy): the same gradients as
    the original, bit for bit, written to its own output, so a frame of one thread never
    overwrites the other's."""
    from nearrigid.paper.dual_graph import FrameGradients

    V, F = _strip(5)
    rng = np.random.default_rng(4)
    X1, X2 = V + 0.1 * rng.normal(size=V.shape), V + 0.1 * rng.normal(size=V.shape)
    grad = FrameGradients(V, F, dual_graph(V, F), chunk=3)
    other = grad.buffers()
    first = grad(X1).copy()
    M2 = other(X2).copy()
    np.testing.assert_array_equal(grad(X1), first)  # other's frame left grad's output alone
    np.testing.assert_array_equal(other(X2), M2)
    assert other.out is not grad.out and not np.shares_memory(other.out, grad.out)
    np.testing.assert_array_equal(other(X1), first)
    assert np.abs(M2 - first).max() > 1e-3
