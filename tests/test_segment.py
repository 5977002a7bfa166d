import numpy as np
import pytest

from helpers import random_rotation
from nearrigid import InputError, adjusted_rand_index, dual_graph, segment


def _assert_parts_connected(seg, faces, frames):
    g = dual_graph(frames[0], faces)
    n_comp, comp = g.components()
    n_pieces, _ = g.label_components(seg.labels)
    assert n_pieces == seg.n_parts, "every part must be one connected patch"
    np.testing.assert_array_equal(np.unique(seg.labels), np.arange(seg.n_parts))


def test_rigid_motion_of_the_whole_mesh_gives_one_part(quadruped):
    rng = np.random.default_rng(0)
    X0 = quadruped.frames[0]
    frames = np.stack([X0] + [X0 @ random_rotation(rng).T + rng.normal(size=3) for _ in range(5)])
    seg = segment(frames, quadruped.faces)
    assert seg.n_parts == 1
    assert seg.deformable.sum() == 0


def test_two_bone_bend_is_cut_at_the_joint_within_one_ring(two_bone):
    seg = segment(two_bone.frames, two_bone.faces)
    assert seg.n_parts == 2
    labels = seg.labels if (seg.labels == two_bone.face_parts).mean() > 0.5 else 1 - seg.labels
    wrong = np.flatnonzero(labels != two_bone.face_parts)
    g = dual_graph(two_bone.frames[0], two_bone.faces)
    # The joint is the plane x = 0; faces one ring away have centroids within one edge length.
    ring = 1.5 * g.edge_length.mean()
    assert np.all(np.abs(g.centroids[wrong, 0]) <= ring), np.abs(g.centroids[wrong, 0]).max()


@pytest.mark.parametrize("name", ["chain", "quadruped"])
def test_articulated_shapes_match_their_known_parts(name, request):
    anim = request.getfixturevalue(name)
    seg = segment(anim.frames, anim.faces)
    ari = adjusted_rand_index(seg.labels, anim.face_parts)
    assert ari >= 0.9, f"{name}: ARI {ari:.3f}, K={seg.n_parts} vs {anim.face_parts.max() + 1}"
    _assert_parts_connected(seg, anim.faces, anim.frames)


def test_labels_survive_a_global_rigid_motion_and_a_face_permutation(chain):
    seg = segment(chain.frames, chain.faces)
    R = random_rotation(np.random.default_rng(7))
    moved = chain.frames @ R.T + np.array([3.0, -2.0, 5.0])
    seg_moved = segment(moved, chain.faces)
    assert adjusted_rand_index(seg.labels, seg_moved.labels) == pytest.approx(1.0)
    perm = np.random.default_rng(8).permutation(len(chain.faces))
    seg_perm = segment(chain.frames, chain.faces[perm])
    back = np.empty_like(seg_perm.labels)
    back[perm] = seg_perm.labels
    assert adjusted_rand_index(seg.labels, back) >= 0.99


def test_inputs_are_not_mutated(two_bone):
    frames = two_bone.frames.copy()
    faces = two_bone.faces.copy()
    frames.setflags(write=False)
    faces.setflags(write=False)
    segment(frames, faces)
    np.testing.assert_array_equal(frames, two_bone.frames)
    np.testing.assert_array_equal(faces, two_bone.faces)


def test_landmark_averages_pick_the_same_parts_as_the_exact_all_pairs_form(quadruped, two_bone):
    for anim in (quadruped, two_bone):
        approx = segment(anim.frames, anim.faces, n_landmarks=128)
        exact = segment(anim.frames, anim.faces, n_landmarks=None)
        assert approx.n_parts == exact.n_parts
        assert adjusted_rand_index(approx.labels, exact.labels) >= 0.97


def test_result_carries_features_distances_and_timings(quadruped):
    seg = segment(quadruped.frames, quadruped.faces)
    assert seg.labels.dtype == np.int64 and seg.labels.shape == (len(quadruped.faces),)
    assert len(seg.feature_faces) == seg.n_parts
    for k, feats in enumerate(seg.feature_faces):
        assert np.all(seg.labels[feats] == k)
    assert seg.D.shape == (len(seg.pairs),) and np.all(np.isfinite(seg.D)) and np.all(seg.D >= 0)
    assert set(seg.timings) >= {"deformation", "features", "clustering", "smoothing"}


def test_parameters_are_checked():
    X = np.zeros((2, 3, 3))
    with pytest.raises(InputError, match="delta"):
        segment(X, [[0, 1, 2]], delta=1.5)
    with pytest.raises(TypeError):
        segment(X, [[0, 1, 2]], not_a_parameter=1)


@pytest.mark.parametrize(
    "frames, faces, match",
    [
        (np.zeros((2, 4, 3)), np.zeros((2, 2), int), "triangles"),
        (np.zeros((1, 4, 3)), np.array([[0, 1, 2]]), "at least 2 frames"),
        (np.zeros((2, 4)), np.array([[0, 1, 2]]), "shape"),
        (np.where(np.arange(24).reshape(2, 4, 3) == 5, np.nan, 1.0), np.array([[0, 1, 2]]), "NaN"),
        (np.where(np.arange(24).reshape(2, 4, 3) == 5, np.inf, 1.0), np.array([[0, 1, 2]]), "NaN/inf"),
        (np.zeros((2, 4, 3)), np.array([[0, 1, 4]]), "range"),
        (np.zeros((2, 4, 3)), np.array([[0, -1, 2]]), "range"),
    ],
)
def test_bad_input_raises_value_error_naming_the_problem(frames, faces, match):
    with pytest.raises(ValueError, match=match):
        segment(frames, faces)


def test_messy_mesh_segments_every_component_without_nan(two_bone, chain):
    # Two components, a zero-area face, a non-manifold fin and an open hole.
    Xa, Fa = two_bone.frames, two_bone.faces
    Xb, Fb = chain.frames[: len(Xa)], chain.faces
    Xb = Xb + np.array([10.0, 0, 0])
    X = np.concatenate([Xa, Xb], axis=1)
    F = np.concatenate([Fa, Fb + Xa.shape[1]])
    F = np.delete(F, [5, 6, 7], axis=0)  # open a hole
    # Non-manifold: a fin triangle on an existing edge, moving with that edge's first vertex.
    a, b = F[100, 0], F[100, 1]
    tip = X[:, a] + np.array([0, 0, 0.3])
    X = np.concatenate([X, tip[:, None]], axis=1)
    F = np.concatenate([F, [[a, b, X.shape[1] - 1]]])
    # Zero-area face: three collinear vertices.
    base = X.shape[1]
    line = X[:, [a]] + np.linspace(0, 0.1, 3)[None, :, None] * np.array([1.0, 0, 0])
    X = np.concatenate([X, line], axis=1)
    F = np.concatenate([F, [[base, base + 1, base + 2]]])
    seg = segment(X, F)
    assert np.all(np.isfinite(seg.D))
    assert seg.labels.shape == (len(F),)
    g = dual_graph(X[0], F)
    _, comp = g.components()
    # No part spans the two bodies, and each body is cut at its joints (two_bone: 2, chain: 4).
    body = comp[np.arange(len(F))] == comp[0]
    assert not np.intersect1d(seg.labels[body], seg.labels[~body]).size
    assert len(np.unique(seg.labels[body])) >= 2 and len(np.unique(seg.labels[~body])) >= 3
    # The two real components keep their own parts: no label spans both.
    comp_of_label = [np.unique(comp[seg.labels == k]) for k in range(seg.n_parts)]
    assert all(len(c) == 1 for c in comp_of_label)
    # Each of the two articulated components is cut into several parts.
    big = np.argsort(np.bincount(comp))[-2:]
    for c in big:
        assert len(np.unique(seg.labels[comp == c])) >= 2
