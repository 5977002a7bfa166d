import numpy as np
import pytest

from helpers import random_rotation
from nearrigid import InputError, deformation_gradients, degenerate_faces, reference_frames_inverse


def _mesh():
    rng = np.random.default_rng(1)
    V = rng.normal(size=(30, 3))
    F = np.array([rng.choice(30, 3, replace=False) for _ in range(40)], dtype=np.int64)
    return V, F


def test_affine_map_is_recovered_exactly_per_face():
    V, F = _mesh()
    rng = np.random.default_rng(2)
    A = [rng.normal(size=(3, 3)) + 2 * np.eye(3) for _ in range(3)]
    frames = np.stack([V] + [V @ a.T + rng.normal(size=3) for a in A])
    M = deformation_gradients(frames, F)
    assert M.shape == (4, len(F), 3, 3)
    np.testing.assert_allclose(M[0], np.broadcast_to(np.eye(3), M[0].shape), atol=1e-10)
    for t, a in enumerate(A, start=1):
        # Sumner's fourth vertex is the normal over sqrt(|n|): only an affine map that scales the
        # normal direction like sqrt(det) is recovered exactly in the third column. Test the in-plane
        # action instead, which must be exact for any affine map.
        e1 = V[F[:, 1]] - V[F[:, 0]]
        e2 = V[F[:, 2]] - V[F[:, 0]]
        np.testing.assert_allclose(np.einsum("fab,fb->fa", M[t], e1), e1 @ a.T, atol=1e-9)
        np.testing.assert_allclose(np.einsum("fab,fb->fa", M[t], e2), e2 @ a.T, atol=1e-9)


def test_similarity_map_is_recovered_exactly_including_normal_column():
    V, F = _mesh()
    rng = np.random.default_rng(3)
    R = random_rotation(rng)
    frames = np.stack([V, V @ R.T + 5.0])
    M = deformation_gradients(frames, F)
    np.testing.assert_allclose(M[1], np.broadcast_to(R, M[1].shape), atol=1e-10)


def test_rigid_motion_gives_identical_gradients_on_all_faces():
    V, F = _mesh()
    rng = np.random.default_rng(4)
    frames = np.stack([V] + [V @ random_rotation(rng).T + rng.normal(size=3) for _ in range(4)])
    M = deformation_gradients(frames, F)
    for t in range(5):
        np.testing.assert_allclose(M[t], np.broadcast_to(M[t, 0], M[t].shape), atol=1e-10)


def test_fourth_vertex_is_scaled_by_square_root_of_normal_length():
    V = np.array([[0.0, 0, 0], [2, 0, 0], [0, 2, 0]])
    F = np.array([[0, 1, 2]])
    Vinv, degenerate = reference_frames_inverse(V, F)
    frame = np.linalg.inv(Vinv[0])
    # |e1 x e2| = 4, so the third column is the unit normal times sqrt(4) = 2.
    np.testing.assert_allclose(frame[:, 2], [0, 0, 2.0], atol=1e-12)
    assert not degenerate.any()


def test_degenerate_faces_stay_finite_and_are_flagged():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]])
    F = np.array([[0, 1, 2], [0, 1, 3]])  # second face is collinear
    assert degenerate_faces(V, F).tolist() == [False, True]
    frames = np.stack([V, V * 2])
    assert np.all(np.isfinite(deformation_gradients(frames, F)))


def test_degenerate_faces_measures_float32_vertices_in_float64():
    """A sliver of double area 3.6e-9 (threshold 1e-8 of the mean, 5e-9) given as float32
    vertices: in float32 arithmetic its area comes out 8.3e-9 and it would pass as a good face."""
    V = np.array([[3.3574931621551514, -0.06169513240456581, -1.090278148651123],
                  [2.4654810428619385, 0.17003639042377472, -1.4783697128295898],
                  [2.984299659729004, -0.9236871004104614, -0.747208833694458],
                  [3.0898895263671875, 0.007824324071407318, -1.2067055702209473],
                  [2.1978774070739746, 0.23955585062503815, -1.594797134399414],
                  [2.643883466720581, 0.12369008362293243, -1.4007513523101807]], dtype=np.float32)
    F = np.array([[0, 1, 2], [3, 4, 5]])
    assert degenerate_faces(V, F).tolist() == [False, True]
    assert degenerate_faces(V.astype(np.float64), F).tolist() == [False, True]


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e3])
def test_degenerate_faces_are_the_same_at_any_scale(scale):
    """The threshold is relative to the mean area: a sliver of 1e-9 of it is flagged whatever
    the units, a face of 1e-7 of it never."""
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [3, 0, 0], [2.5, 1e-9, 0], [2.5, 1e-7, 0]])
    F = np.array([[0, 1, 2], [3, 4, 5], [3, 4, 6]])
    assert degenerate_faces(scale * V, F).tolist() == [False, True, False]
    assert reference_frames_inverse(scale * V, F)[1].tolist() == [False, True, False]


def test_a_fully_collapsed_mesh_is_all_degenerate():
    V = np.ones((4, 3))
    F = np.array([[0, 1, 2], [1, 2, 3], [0, 2, 3]])
    flags = degenerate_faces(V, F)
    np.testing.assert_array_equal(F[flags], F)  # a boolean mask: every face selected
    Vinv, degenerate = reference_frames_inverse(V, F)
    np.testing.assert_array_equal(F[degenerate], F)
    assert np.all(np.isfinite(Vinv))


def test_inputs_are_not_mutated():
    V, F = _mesh()
    frames = np.stack([V, V * 1.5])
    frames_copy, F_copy = frames.copy(), F.copy()
    deformation_gradients(frames, F)
    np.testing.assert_array_equal(frames, frames_copy)
    np.testing.assert_array_equal(F, F_copy)


@pytest.mark.parametrize(
    "frames, faces, match",
    [
        (np.zeros((2, 5, 2)), np.zeros((1, 3), int), "shape"),
        (np.zeros((2, 5, 3)), np.zeros((1, 4), int), "triangles"),
        (np.zeros((2, 5, 3)), np.array([[0, 1, 7]]), "range"),
        (np.full((2, 5, 3), np.nan), np.array([[0, 1, 2]]), "finite"),
    ],
)
def test_bad_input_raises(frames, faces, match):
    with pytest.raises(InputError, match=match):
        deformation_gradients(frames, faces)


def test_a_different_affine_map_per_face_is_recovered_on_each_face():
    rng = np.random.default_rng(5)
    m = 25
    V = rng.normal(size=(3 * m, 3))
    F = np.arange(3 * m, dtype=np.int64).reshape(m, 3)  # every face has its own vertices
    A = rng.normal(size=(m, 3, 3)) + 3 * np.eye(3)
    S = np.stack([random_rotation(rng) * rng.uniform(0.5, 2.0) for _ in range(m)])
    X_affine = np.einsum("fab,fkb->fka", A, V[F]).reshape(-1, 3)
    X_similar = np.einsum("fab,fkb->fka", S, V[F]).reshape(-1, 3)
    M = deformation_gradients(np.stack([V, X_affine, X_similar]), F)
    e = V[F[:, 1:]] - V[F[:, [0]]]  # (m, 2, 3) in-plane edges
    Me = np.einsum("fab,fkb->fka", M[1], e)
    np.testing.assert_allclose(Me, np.einsum("fab,fkb->fka", A, e), atol=1e-9)
    np.testing.assert_allclose(M[2], S, atol=1e-9)


def test_a_lone_reference_pose_has_identity_gradients():
    # One frame is allowed: its gradients (relative to itself) are the identity.
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    F = np.array([[0, 1, 2], [0, 3, 1]])
    M = deformation_gradients(V[None], F)
    np.testing.assert_allclose(M, np.broadcast_to(np.eye(3), (1, 2, 3, 3)), atol=1e-12)


def test_frames_and_gradients_of_float32_positions_are_computed_in_float64():
    """float32 input is promoted before any arithmetic: the same inverse frames and gradients,
    to float64 round-off, as from the same values given as float64."""
    from nearrigid import frame_gradients

    V, F = _mesh()
    V32 = (V + 100.0).astype(np.float32)  # far from the origin: float32 arithmetic would show
    X32 = (V32 * np.float32(1.01) + np.float32(0.5)).astype(np.float32)
    Vinv, deg = reference_frames_inverse(V32, F)
    Vinv64, deg64 = reference_frames_inverse(V32.astype(np.float64), F)
    assert Vinv.dtype == np.float64
    np.testing.assert_allclose(Vinv, Vinv64, rtol=1e-12, atol=1e-12)
    M = frame_gradients(Vinv64, X32, F)
    np.testing.assert_allclose(M, frame_gradients(Vinv64, X32.astype(np.float64), F), rtol=1e-12, atol=1e-12)


def _sliver_at_the_threshold(step: int):
    """A unit right triangle and a sliver of legs 1 and ``t``, ``t`` moved ``step`` ulps from
    ``DEGENERATE_AREA_RTOL`` x the mean doubled area; the sliver's doubled area is ``t`` to the last
    bit (axis-aligned legs: the cross product is ``(0, 0, t)`` and ``sqrt(t**2) == t``)."""
    from nearrigid.constants import DEGENERATE_AREA_RTOL

    t = 1e-8
    for _ in range(10):  # fixed point of t = RTOL * mean(1, t); the sliver barely moves the mean
        t = DEGENERATE_AREA_RTOL * np.mean([1.0, t])
    threshold = DEGENERATE_AREA_RTOL * np.mean([1.0, t])
    assert t == threshold
    for _ in range(abs(step)):
        t = np.nextafter(t, np.inf if step > 0 else 0.0)
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [3, 0, 0], [2, t, 0]])
    F = np.array([[0, 1, 2], [3, 4, 5]])
    return V, F


@pytest.mark.parametrize("step, flagged", [(0, True), (-1, True), (1, False)])
def test_a_face_exactly_at_the_area_threshold_is_degenerate(step, flagged):
    """The documented convention: a doubled area at or below ``DEGENERATE_AREA_RTOL`` x the mean
    is degenerate, one ulp above it is not (the threshold itself moves by far less than an ulp)."""
    V, F = _sliver_at_the_threshold(step)
    assert degenerate_faces(V, F).tolist() == [False, flagged]
    assert reference_frames_inverse(V, F)[1].tolist() == [False, flagged]


@pytest.mark.parametrize("collapse", [False, True])
def test_reference_inverses_in_blocks_equal_one_pass_bit_for_bit(monkeypatch, collapse):
    # The inverses are formed and inverted block by block (memory); every face on its own, so the
    # blocks must not change a bit, with and without a degenerate face (pseudo-inverse path).
    import nearrigid.paper.gradients as gradients

    rng = np.random.default_rng(11)
    V = rng.normal(size=(60, 3))
    F = np.array([rng.choice(60, 3, replace=False) for _ in range(97)])
    if collapse:
        V[F[5, 2]] = V[F[5, 0]]  # face 5 collapses to a segment
    whole, bad = gradients.reference_frames_inverse(V, F)
    assert bad.any() == collapse
    monkeypatch.setattr(gradients, "_INVERSE_BLOCK", 7)
    blocked, bad7 = gradients.reference_frames_inverse(V, F)
    np.testing.assert_array_equal(bad7, bad)
    np.testing.assert_array_equal(blocked, whole)
    E, _ = gradients._sumner_frames(V, F)
    np.testing.assert_allclose(np.einsum("fab,fbc->fac", blocked[~bad], E[~bad]), np.broadcast_to(np.eye(3), (int((~bad).sum()), 3, 3)),
                               rtol=0, atol=1e-9)


@pytest.mark.parametrize("scale", [1e-150, 1.0, 1e150])
def test_the_area_shortcut_of_degenerate_faces_is_the_sumner_frames_area_bit_for_bit(scale):
    """``degenerate_faces`` skips the frames; its doubled areas must be the very values the
    frames' normals give (``reference_frames_inverse`` flags by those), slivers included."""
    from nearrigid.paper.gradients import _double_areas, _sumner_frames

    rng = np.random.default_rng(3)
    V = rng.normal(size=(300, 3)) * scale
    V[:40] = V[40:80] + 1e-9 * scale * rng.normal(size=(40, 3))  # near-coincident corners: slivers
    F = rng.integers(0, 300, size=(2000, 3))
    with np.errstate(over="ignore"):
        np.testing.assert_array_equal(_double_areas(V, F), _sumner_frames(V, F)[1])
        np.testing.assert_array_equal(degenerate_faces(V, F), reference_frames_inverse(V, F)[1])
