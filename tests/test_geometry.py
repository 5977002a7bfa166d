"""The mesh primitives of nearrigid.geometry: analytic normals, areas, per-face maxima and Kabsch fits."""

import numpy as np
import pytest

from nearrigid.geometry import face_area_vectors, face_areas, face_max, face_normals, fit_weighted_rigid_motions, kabsch_rotation, weighted_kabsch


def _rotation(axis, angle):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_face_normals_and_areas_of_a_right_triangle_and_a_degenerate_one():
    V = np.array([[0.0, 0, 0], [2, 0, 0], [0, 3, 0], [1, 0, 0]])
    F = np.array([[0, 1, 2], [0, 2, 1], [0, 1, 3]])  # counter-clockwise, clockwise, collinear
    np.testing.assert_allclose(face_area_vectors(V, F), [[0, 0, 6], [0, 0, -6], [0, 0, 0]], rtol=0, atol=0)
    np.testing.assert_allclose(face_areas(V, F), [3.0, 3.0, 0.0], rtol=1e-15, atol=0)
    n, a = face_normals(V, F)
    np.testing.assert_allclose(n, [[0, 0, 1], [0, 0, -1], [0, 0, 0]], rtol=0, atol=0)  # a zero-area face: zero normal
    np.testing.assert_allclose(a, [3.0, 3.0, 0.0], rtol=1e-15, atol=0)


def test_face_areas_follow_a_rotation_and_a_uniform_scale():
    rng = np.random.default_rng(0)
    V = rng.standard_normal((30, 3))
    F = rng.integers(0, 30, (40, 3))
    R = _rotation([1, 2, 3], 0.7)
    np.testing.assert_allclose(face_areas(2.5 * V @ R.T + 4.0, F), 6.25 * face_areas(V, F), rtol=1e-12, atol=1e-12)
    n0, _ = face_normals(V, F)
    n1, _ = face_normals(V @ R.T, F)
    np.testing.assert_allclose(n1, n0 @ R.T, rtol=0, atol=1e-12)


def test_face_max_is_the_largest_value_over_each_faces_edges_and_zero_without_any():
    pairs = np.array([[0, 1], [1, 2], [0, 2], [2, 3]])
    values = np.array([5.0, 1.0, 2.0, 7.0])
    np.testing.assert_array_equal(face_max(pairs, values, 5), [5.0, 5.0, 7.0, 7.0, 0.0])
    np.testing.assert_array_equal(face_max(np.zeros((0, 2), dtype=np.int64), np.zeros(0), 2), [0.0, 0.0])


def test_kabsch_rotation_recovers_a_rotation_and_never_returns_a_reflection():
    rng = np.random.default_rng(1)
    a = rng.standard_normal((20, 3))
    R = _rotation([0.3, -1, 2], 2.1)
    H = a.T @ (a @ R.T)  # sum a b^T with b = R a
    np.testing.assert_allclose(kabsch_rotation(H), R, rtol=0, atol=1e-12)
    # A mirror image: the best proper rotation, det +1 (the reflection's sign fix).
    M = np.diag([1.0, 1.0, -1.0])
    got = kabsch_rotation(a.T @ (a @ M.T))
    np.testing.assert_allclose(np.linalg.det(got), 1.0, rtol=1e-12)
    np.testing.assert_allclose(got @ got.T, np.eye(3), rtol=0, atol=1e-12)
    # Batched over leading axes.
    stack = np.stack([H, a.T @ a])
    np.testing.assert_allclose(kabsch_rotation(stack[None]), np.stack([R, np.eye(3)])[None], rtol=0, atol=1e-12)


def test_weighted_kabsch_recovers_every_frames_motion_and_ignores_zero_weight_outliers():
    rng = np.random.default_rng(2)
    P = rng.standard_normal((25, 3))
    Rs = np.stack([_rotation([1, 0, 0], 0.0), _rotation([0, 1, 1], 1.0), _rotation([1, -2, 0.5], -2.5)])
    ts = np.array([[0.0, 0, 0], [1, 2, 3], [-5, 0.5, 2]])
    Q = np.einsum("tab,vb->tva", Rs, P) + ts[:, None, :]
    w = rng.uniform(0.5, 2.0, 25)
    w[:3] = 0.0
    Q[:, :3] += 100.0  # moved far, weightless: no effect
    R, t = weighted_kabsch(P, Q, w)
    np.testing.assert_allclose(R, Rs, rtol=0, atol=1e-12)
    np.testing.assert_allclose(t, ts, rtol=0, atol=1e-11)


def test_weighted_kabsch_of_noisy_points_is_the_least_squares_optimum():
    rng = np.random.default_rng(3)
    P = rng.standard_normal((40, 3))
    Q = (P @ _rotation([1, 1, 0], 0.4).T + 0.1 * rng.standard_normal((40, 3)))[None]
    w = rng.uniform(0.1, 1.0, 40)
    R, t = weighted_kabsch(P, Q, w)

    def cost(R, t):
        return float(w @ ((P @ R.T + t - Q[0]) ** 2).sum(axis=1))

    best = cost(R[0], t[0])
    for k in range(20):  # small rotations and shifts of the optimum never do better
        dR = _rotation(rng.standard_normal(3), 1e-3)
        assert cost(dR @ R[0], t[0] + 1e-3 * rng.standard_normal(3)) >= best


def test_membership_fits_recover_each_parts_motion_and_zero_residuals():
    rng = np.random.default_rng(4)
    n, T = 30, 3
    X0 = rng.standard_normal((n, 3))
    part = np.repeat([0, 1], n // 2)
    motions = [(_rotation([0, 0, 1], 0.5 * t), np.array([t, 0.0, 0])) for t in range(T)]
    motions1 = [(_rotation([1, 0, 0], -0.3 * t), np.array([0.0, t, 1])) for t in range(T)]
    X = np.empty((T, n, 3))
    for t in range(T):
        X[t, part == 0] = X0[part == 0] @ motions[t][0].T + motions[t][1]
        X[t, part == 1] = X0[part == 1] @ motions1[t][0].T + motions1[t][1]
    X[0] = X0
    R, tr, sq = fit_weighted_rigid_motions(X, part, np.arange(n), np.ones(n), 2, residuals=True)
    for t in range(T):
        np.testing.assert_allclose(R[0, t], motions[t][0] if t else np.eye(3), rtol=0, atol=1e-12)
        np.testing.assert_allclose(R[1, t], motions1[t][0] if t else np.eye(3), rtol=0, atol=1e-12)
        np.testing.assert_allclose(tr[1, t], motions1[t][1] if t else 0.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sq, 0.0, atol=1e-20 + 1e-12 * n)


@pytest.mark.parametrize("shared", [False, True])
def test_membership_fits_equal_weighted_kabsch_on_each_part(shared):
    # One vertex set per part, possibly overlapping (a vertex in two parts, as on a boundary).
    rng = np.random.default_rng(5)
    n, T = 20, 4
    X = rng.standard_normal((T, n, 3))
    members = [np.arange(0, 12), np.arange(8 if shared else 12, n)]
    part = np.concatenate([np.full(len(m), k) for k, m in enumerate(members)])
    vertex = np.concatenate(members)
    w = rng.uniform(0.2, 3.0, len(vertex))
    R, t = fit_weighted_rigid_motions(X, part, vertex, w, 2)
    for k, m in enumerate(members):
        Rk, tk = weighted_kabsch(X[0, m], X[:, m], w[part == k])
        np.testing.assert_allclose(R[k], Rk, rtol=0, atol=1e-10)
        np.testing.assert_allclose(t[k], tk, rtol=0, atol=1e-10)


def test_vertex_normals_of_a_regular_tetrahedron_point_away_from_its_centre_and_follow_a_rotation():
    from nearrigid.geometry import vertex_normals

    V = np.array([[1.0, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1], [5, 5, 5]])  # the last in no face
    F = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    N = vertex_normals(V, F)
    np.testing.assert_allclose(N[:4], V[:4] / np.sqrt(3.0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(N[4], [0.0, 0.0, 1.0], rtol=0, atol=0)
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    np.testing.assert_allclose(vertex_normals(V @ R.T * 3.0, F)[:4], N[:4] @ R.T, rtol=0, atol=1e-12)


@pytest.mark.parametrize("residuals", [False, True])
def test_membership_fits_frame_by_frame_equal_all_frames_at_once_bit_for_bit(monkeypatch, residuals):
    # A large animation is fitted one frame at a time (no transposed copy of the frames); the
    # refinement compares errors of such fits, so both paths must give the same bits.
    import nearrigid.geometry as geometry

    rng = np.random.default_rng(6)
    n, T = 400, 7
    X = rng.standard_normal((T, n, 3)) * 3.0 + 1.5
    vertex = np.concatenate([np.arange(n), rng.choice(n, 60, replace=False)])
    part = np.concatenate([rng.integers(0, 5, n), rng.integers(0, 5, 60)])
    w = rng.uniform(0.1, 2.0, len(vertex))
    at_once = fit_weighted_rigid_motions(X, part, vertex, w, 5, residuals=residuals)
    monkeypatch.setattr(geometry, "_FIT_BLOCK_VALUES", 3 * n)
    by_frame = fit_weighted_rigid_motions(X, part, vertex, w, 5, residuals=residuals)
    for a, b in zip(at_once, by_frame):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(geometry.np.einsum("tva->ta", X) / n, X.mean(axis=1))
