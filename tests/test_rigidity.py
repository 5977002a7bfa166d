"""The piecewise-rigid error (each vertex follows its part's best rigid motion), analytically."""

import numpy as np
import pytest

import nearrigid
from nearrigid.rotations import closest_rotation


def hinge_strip(angles):
    """A flat strip x in {-1, 0, 1}, z in {-1, 1} folded about the z axis into a V.

    Frame t puts (x, 0, z) at (x cos a_t, |x| sin a_t, z): each half turns about the hinge line
    x = y = 0 by +-a_t. Faces 0, 1 are the left square, 2, 3 the right one.
    """
    P = np.array([[x, 0.0, z] for z in (-1.0, 1.0) for x in (-1.0, 0.0, 1.0)])
    F = np.array([[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4]])
    frames = [P]
    for a in angles:
        Q = P.copy()
        Q[:, 0] = P[:, 0] * np.cos(a)
        Q[:, 1] = np.abs(P[:, 0]) * np.sin(a)
        frames.append(Q)
    return np.array(frames), F


def random_rigid(rng, X):
    """Every frame of X moved by its own random rotation and translation (frame 0 kept)."""
    out = X.copy()
    for t in range(1, len(X)):
        R = closest_rotation(rng.normal(size=(3, 3))[None])[0]
        out[t] = X[t] @ R.T + rng.normal(size=3)
    return out


def test_two_rigid_halves_have_zero_error_one_part_the_hand_computed_one():
    angles = np.array([0.3, 0.7, 1.1])
    X, F = hinge_strip(angles)
    two = nearrigid.rigidity_error(X, F, [0, 0, 1, 1])
    assert two.overall < 1e-9
    np.testing.assert_allclose(two.per_part, 0, atol=1e-9)

    # One part: by symmetry the best rotation is the identity and the translation the centroid
    # shift (0, 2/3 sin a, 0). The four outer vertices miss by (1 - cos a) in x and sin a / 3 in
    # y, the two hinge vertices by 2/3 sin a in y: 4 (1 - cos a)^2 + 4/3 sin^2 a per frame;
    # n = 6 vertices, T = 4 frames (the reference counts), bbox diagonal 2 sqrt 2.
    sq = np.sum(4 * (1 - np.cos(angles)) ** 2 + 4 / 3 * np.sin(angles) ** 2)
    expected = 1000 * np.sqrt(sq / (3 * 6 * 4)) / (2 * np.sqrt(2))
    one = nearrigid.rigidity_error(X, F, [0, 0, 0, 0])
    np.testing.assert_allclose(one.overall, expected, rtol=1e-10)
    np.testing.assert_allclose(one.per_part, [expected], rtol=1e-10)
    assert expected > 50  # large bends: the check above is not a near-zero coincidence

    # A rigid motion of each whole frame changes nothing: the fits absorb it.
    moved = random_rigid(np.random.default_rng(3), X)
    np.testing.assert_allclose(nearrigid.rigidity_error(moved, F, [0, 0, 0, 0]).overall, expected, rtol=1e-8)
    assert nearrigid.rigidity_error(moved, F, [0, 0, 1, 1]).overall < 1e-8


def test_per_vertex_parts_of_a_rigid_skin_are_measured_the_same_way():
    """A per-vertex model (every vertex one bone), as a rigid skin gives, through the same code."""
    rng = np.random.default_rng(5)
    n, T, K = 300, 6, 4
    P = rng.normal(size=(n, 3))
    bone = rng.integers(0, K, size=n)
    R = closest_rotation(rng.normal(size=(K * T, 3, 3))).reshape(K, T, 3, 3)
    t = rng.normal(size=(K, T, 3))
    R[:, 0], t[:, 0] = np.eye(3), 0.0
    X = np.einsum("vtab,vb->tva", R[bone], P) + np.swapaxes(t[bone], 0, 1)
    assert nearrigid.piecewise_rigid_error(X, bone).overall < 1e-9

    # Noise of known size on every coordinate: the error is its RMS over 1000 / d (the fits
    # absorb ~ 6 K / (3 n T) of it: 12 parameters per part and frame, here under 3 %).
    sigma = 1e-3
    noisy = X + rng.normal(scale=sigma, size=X.shape)
    noisy[0] = X[0]
    d = np.linalg.norm(P.max(axis=0) - P.min(axis=0))
    expected = 1000 * sigma * np.sqrt((T - 1) / T) / d
    np.testing.assert_allclose(nearrigid.piecewise_rigid_error(noisy, bone).overall, expected, rtol=0.08)


def test_the_face_measure_is_the_vertex_measure_of_the_majority_parts():
    syn = nearrigid.articulated_animation("quadruped", n_frames=8, target_faces=3000, blend=0.3, seed=2)
    X, F = syn.frames, syn.faces
    labels = nearrigid.validate.compact_labels(syn.face_parts)  # the numbering rigidity_error uses
    vp = nearrigid.vertex_labels(X[0], F, labels)
    a = nearrigid.rigidity_error(X, F, labels)
    b = nearrigid.piecewise_rigid_error(X, vp, int(labels.max()) + 1)
    assert a.overall == b.overall
    np.testing.assert_array_equal(a.per_part, b.per_part)
    # Blended joints: clearly above zero, and one part for everything is far worse.
    assert 0.5 < a.overall < nearrigid.rigidity_error(X, F, np.zeros(len(F), dtype=np.int64)).overall / 3


def test_a_vertex_follows_the_part_with_most_incident_area_not_the_largest_face():
    # Vertex 0 at the centre: one big face of part 0 (area 2), two faces of part 1 (1.5 each).
    V = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [-1, 0, 0], [0, -3, 0], [1, -1, 0]], dtype=float)
    F = np.array([[0, 1, 2], [0, 3, 4], [0, 4, 5]])
    tri = V[F]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    np.testing.assert_allclose(area, [2.0, 1.5, 1.5])
    assert nearrigid.vertex_labels(V, F, [0, 1, 1])[0] == 1
    assert nearrigid.vertex_labels(V, F, [1, 0, 0])[0] == 0
    assert nearrigid.vertex_labels(V, F, [0, 1, 2])[0] == 0  # now part 0 holds the most


def majority_area_vertex_labels(V, F, labels):
    """The definition, densely: area per (vertex, part), argmax, ties to the lowest part."""
    tri = V[F]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    K = int(np.max(labels)) + 1
    A = np.zeros((len(V), K))
    touched = np.zeros((len(V), K), dtype=bool)
    np.add.at(A, (F.ravel(), np.repeat(labels, 3)), np.repeat(area, 3))
    touched[F.ravel(), np.repeat(labels, 3)] = True
    A[~touched] = -np.inf
    out = np.argmax(A, axis=1)  # first maximum: the lowest part
    out[~touched.any(axis=1)] = -1
    return out


def test_vertex_labels_match_the_dense_definition_with_ties_and_zero_areas():
    rng = np.random.default_rng(7)
    for _ in range(200):
        V = rng.integers(0, 3, size=(25, 3)).astype(float)  # many equal and zero areas
        F = rng.integers(0, 20, size=(50, 3))                # vertices 20..24 unreferenced
        labels = rng.integers(0, 4, size=50)
        np.testing.assert_array_equal(nearrigid.vertex_labels(V, F, labels), majority_area_vertex_labels(V, F, labels))


def test_bad_vertex_parts_are_refused():
    X, F = hinge_strip([0.3])
    with pytest.raises(nearrigid.InputError, match="vertex_part"):
        nearrigid.piecewise_rigid_error(X, np.zeros(5, dtype=np.int64))
    with pytest.raises(nearrigid.InputError, match="vertex_part"):
        nearrigid.piecewise_rigid_error(X, np.full(6, -1))
    with pytest.raises(nearrigid.InputError, match="n_parts"):
        nearrigid.piecewise_rigid_error(X, np.arange(6), 3)


def test_residuals_summed_on_two_threads_equal_one_thread_bit_for_bit(monkeypatch):
    # A large mesh sums its parts' residuals on two threads, half the parts each: every vertex by
    # the same operations, so the error must be the one-thread error to the bit.
    import nearrigid.rigidity as rigidity

    rng = np.random.default_rng(8)
    n, T, K = 3000, 5, 7
    X = random_rigid(rng, np.repeat(rng.normal(size=(1, n, 3)), T, axis=0) + 0.01 * rng.normal(size=(T, n, 3)))
    vp = rng.integers(-1, K, n)
    monkeypatch.setattr(rigidity, "PARALLEL_RESIDUAL_VERTICES", 10**9)
    one = nearrigid.piecewise_rigid_error(X, vp, K)
    monkeypatch.setattr(rigidity, "PARALLEL_RESIDUAL_VERTICES", 1)
    monkeypatch.setattr("nearrigid.rotations._threads", lambda n_chunks: 2)
    two = nearrigid.piecewise_rigid_error(X, vp, K)
    assert two.overall == one.overall and two.overall > 0
    np.testing.assert_array_equal(two.per_part, one.per_part)
