"""Part skeleton, rigid and smooth skins (nearrigid.rig.skeleton, nearrigid.rig.skinning)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from helpers import piecewise_rigid, random_rotation

import nearrigid
from nearrigid.rig.skeleton import joint_poses, part_skeleton
from nearrigid.rotations import continuous_quaternions, matrix_quaternions, quaternion_matrices
from nearrigid.constants import SKIN_SAMPLE_PART_MIN
from nearrigid.rig.rotation_joints import rotation_joints
from nearrigid.rig.skinning import _constrained_ls, _fit_sample, rigid_skin, skinning_error, smooth_skin



def _rigid_error(X, vp, R, t):
    rs = rigid_skin(vp, R, t)
    return skinning_error(X, rs.joints, rs.weights, R, t)


def test_quaternions_round_trip_and_continuity():
    rng = np.random.default_rng(0)
    R = np.array([random_rotation(rng) for _ in range(500)] + [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]),
                                                              np.diag([-1.0, -1, 1]), np.eye(3)])
    q = matrix_quaternions(R)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-14)
    np.testing.assert_allclose(quaternion_matrices(q), R, atol=1e-13)
    np.testing.assert_allclose(quaternion_matrices(-q), R, atol=1e-13)
    # A rotation about z by 0..350 degrees: w changes sign half way; the continuous keys do not jump.
    ang = np.deg2rad(np.arange(0, 360, 10.0))
    Rz = np.zeros((len(ang), 3, 3))
    Rz[:, 0, 0] = Rz[:, 1, 1] = np.cos(ang)
    Rz[:, 1, 0], Rz[:, 0, 1], Rz[:, 2, 2] = np.sin(ang), -np.sin(ang), 1
    qc = continuous_quaternions(matrix_quaternions(Rz)[None], axis=1)[0]
    assert np.all(np.einsum("ti,ti->t", qc[1:], qc[:-1]) > 0.99)
    np.testing.assert_allclose(quaternion_matrices(qc), Rz, atol=1e-13)


def test_quadruped_skeleton_is_the_synthetic_bone_tree(quadruped):
    V0, F = quadruped.frames[0], quadruped.faces
    sk = part_skeleton(V0, F, quadruped.face_parts)
    names = quadruped.part_names
    assert names[sk.root] == "torso"
    assert [None if p < 0 else names[p] for p in sk.parents] == \
        [None if p < 0 else names[p] for p in quadruped.part_parents]
    # Parents come first in `order`.
    pos = np.empty(len(sk.order), dtype=int)
    pos[sk.order] = np.arange(len(sk.order))
    child = sk.parents >= 0
    assert np.all(pos[sk.parents[child]] < pos[child])


def test_two_bone_bend_is_a_two_joint_chain_with_the_child_joint_at_the_bend(two_bone):
    V0, F = two_bone.frames[0], two_bone.faces
    sk = part_skeleton(V0, F, two_bone.face_parts)
    assert len(sk.parents) == 2 and sorted(sk.parents.tolist()) == [-1, sk.root]
    child = 1 - sk.root
    # The bar is 2 long, 0.4 thick and bends about the z axis through x = 0 (the seam).
    edge = np.linalg.norm(V0[F[:, 1]] - V0[F[:, 0]], axis=1).mean()
    np.testing.assert_allclose(sk.joints[child], [0.0, 0.0, 0.0], atol=edge)
    # The root sits at its part's centroid, half a bone away from the bend.
    assert abs(abs(sk.joints[sk.root][0]) - 0.5) < 2 * edge


def test_joint_poses_reproduce_the_part_motions(quadruped):
    X, F, labels, vp = piecewise_rigid(quadruped)
    R, t = nearrigid.fit_rigid_motions(X, vp)
    sk = part_skeleton(X[0], F, labels)
    rot, trans = joint_poses(sk, R, t)
    K, T = R.shape[:2]
    G = np.zeros((K, T, 4, 4))
    for k in sk.order:  # compose local transforms down the tree, as a glTF player does
        L = np.zeros((T, 4, 4))
        L[:, :3, :3], L[:, :3, 3], L[:, 3, 3] = rot[k], trans[k], 1
        G[k] = L if sk.parents[k] < 0 else G[sk.parents[k]] @ L
    ibm = np.tile(np.eye(4), (K, 1, 1))
    ibm[:, :3, 3] = -sk.joints
    S = G @ ibm[:, None]
    np.testing.assert_allclose(S[..., :3, :3], R, atol=1e-12)
    np.testing.assert_allclose(S[..., :3, 3], t, atol=1e-12)


def test_rigid_and_smooth_skins_are_exact_on_a_piecewise_rigid_animation(quadruped):
    X, F, labels, vp = piecewise_rigid(quadruped)
    R, t = nearrigid.fit_rigid_motions(X, vp)
    rs = rigid_skin(vp, R, t)
    assert skinning_error(X, rs.joints, rs.weights, R, t) < 1e-9
    sk = part_skeleton(X[0], F, labels)
    ss = smooth_skin(X, vp, sk.adjacency, R, t, iterations=2)
    # The weights' 1e-9 ridge leaves ~1e-8 (float64): far below float32's ~1e-5 in a file.
    assert skinning_error(X, ss.joints, ss.weights, ss.R, ss.t) < 1e-6


def test_constrained_least_squares_matches_enumerating_every_active_set():
    rng = np.random.default_rng(3)
    n, c = 300, 4
    A = rng.normal(size=(n, 12, c))
    G = np.einsum("vra,vrb->vab", A, A)
    h = np.einsum("vra,vr->va", A, rng.normal(size=(n, 12)) + A.sum(axis=2) / c)
    active = np.ones((n, c), dtype=bool)
    w = _constrained_ls(G, h, active)
    assert np.all(w >= 0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    f = np.einsum("va,vab,vb->v", w, G, w) - 2 * np.einsum("va,va->v", h, w)
    best = np.full(n, np.inf)
    for size in range(1, c + 1):  # exact optimum: the best feasible KKT point over all supports
        for S in itertools.combinations(range(c), size):
            S = list(S)
            M = np.zeros((n, size + 1, size + 1))
            M[:, :size, :size] = 2 * G[:, S][:, :, S]
            M[:, :size, size] = M[:, size, :size] = 1
            rhs = np.concatenate([2 * h[:, S], np.ones((n, 1))], axis=1)
            x = np.linalg.solve(M, rhs[..., None])[:, :size, 0]
            ok = np.all(x >= -1e-12, axis=1)
            ws = np.zeros((n, c))
            ws[:, S] = x
            fs = np.einsum("va,vab,vb->v", ws, G, ws) - 2 * np.einsum("va,va->v", h, ws)
            best = np.where(ok, np.minimum(best, fs), best)
    scale = np.abs(best) + np.einsum("vaa->v", G)
    # The removal-only active set is not guaranteed optimal; it must be within round-off of the
    # optimum on all but a few rows, and never far.
    gap = (f - best) / scale
    assert np.all(gap > -1e-9)
    assert np.mean(gap < 1e-9) > 0.95 and gap.max() < 0.05


def _chain(target_faces: int):
    anim = nearrigid.articulated_animation("chain", n_frames=12, blend=0.25, target_faces=target_faces, n_bones=4)
    X, F, labels = anim.frames, anim.faces, anim.face_parts
    vp = nearrigid.vertex_labels(X[0], F, labels)
    R, t = nearrigid.fit_rigid_motions(X, vp)
    return X, vp, part_skeleton(X[0], F, labels), R, t


def test_smooth_skin_recovers_blended_weights_and_beats_the_rigid_skin():
    X, vp, sk, R, t = _chain(1500)
    rigid = _rigid_error(X, vp, R, t)
    smooth = smooth_skin(X, vp, sk.adjacency, R, t, iterations=6)
    err = skinning_error(X, smooth.joints, smooth.weights, smooth.R, smooth.t)
    assert err < 0.2 * rigid, (err, rigid)
    W = smooth.weights
    assert W.shape[1] <= 4 and np.all(W >= 0)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-12)
    # Influences are the vertex's part or parts adjacent to it.
    own_or_adjacent = (smooth.joints == vp[:, None]) | sk.adjacency[vp[:, None], smooth.joints]
    assert np.all(own_or_adjacent | (W == 0))
    # Seam vertices blend; vertices far from a seam stay on their own part.
    blended = (W > 0.05).sum(axis=1) > 1
    assert 0.05 < blended.mean() < 0.9


def test_smooth_skin_error_falls_with_every_iteration():
    bend = nearrigid.two_bone_bend(n_frames=10, blend=0.15)
    X, F, labels = bend.frames, bend.faces, bend.face_parts
    vp = nearrigid.vertex_labels(X[0], F, labels)
    R, t = nearrigid.fit_rigid_motions(X, vp)
    sk = part_skeleton(X[0], F, labels)
    errs = [_rigid_error(X, vp, R, t)]
    for it in (1, 2, 4):
        s = smooth_skin(X, vp, sk.adjacency, R, t, iterations=it)
        errs.append(skinning_error(X, s.joints, s.weights, s.R, s.t))
    assert all(b <= a * (1 + 1e-9) for a, b in zip(errs, errs[1:])), errs
    assert errs[-1] < 0.7 * errs[0]


def test_smooth_skin_rejects_bad_arguments(two_bone):
    X = two_bone.frames
    vp = np.zeros(X.shape[1], dtype=np.int64)
    R = np.tile(np.eye(3), (1, X.shape[0], 1, 1))
    t = np.zeros((1, X.shape[0], 3))
    with pytest.raises(nearrigid.InputError, match="vertex_part"):
        smooth_skin(X, vp[:-1], np.zeros((1, 1), bool), R, t)
    with pytest.raises(nearrigid.InputError, match="max_influences"):
        smooth_skin(X, vp, np.zeros((1, 1), bool), R, t, max_influences=0)


def test_smooth_skin_is_the_same_at_any_scale():
    """Fitted in the unit frame: 1e150 and 1e-150 units give the same weights and scaled motions."""
    bend = nearrigid.two_bone_bend(n_frames=6, blend=0.15)
    X, F, labels = bend.frames, bend.faces, bend.face_parts
    vp = nearrigid.vertex_labels(X[0], F, labels)
    sk = part_skeleton(X[0], F, labels)
    R, t = nearrigid.fit_rigid_motions(X, vp)
    ref = smooth_skin(X, vp, sk.adjacency, R, t, iterations=3)
    for s in (1e150, 1e-150):
        got = smooth_skin(X * s, vp, sk.adjacency, R, t * s, iterations=3)
        np.testing.assert_allclose(got.weights, ref.weights, atol=1e-9)
        np.testing.assert_allclose(got.R, ref.R, atol=1e-9)
        np.testing.assert_allclose(got.t / s, ref.t, atol=1e-9)


def _jointed_chain():
    X, vp, sk, R, t = _chain(8000)
    Rc, tc, tree = rotation_joints(X, vp, sk.parents, R, t, sk.joints)
    return X, vp, sk, Rc, tc, tree


@pytest.mark.parametrize("jointed", [False, True])
def test_smooth_skin_fitted_on_a_vertex_sample_plays_like_the_full_fit(jointed):
    """The million-vertex path: motions fitted on a sample, then every vertex's weights solved once."""
    X, vp, sk, R, t, tree = _jointed_chain()
    n = X.shape[1]
    kw = {"iterations": 4, "tree": tree if jointed else None}
    full = smooth_skin(X, vp, sk.adjacency, R, t, max_vertices=n, **kw)
    ticks = []
    fast = smooth_skin(X, vp, sk.adjacency, R, t, max_vertices=n // 8, progress=lambda i, m: ticks.append((i, m)), **kw)
    assert ticks == [(i, 5) for i in range(1, 6)]  # the four alternations, then the pass over every vertex
    rigid = skinning_error(X, *_one_hot(vp), R, t)
    e_full = skinning_error(X, full.joints, full.weights, full.R, full.t)
    e_fast = skinning_error(X, fast.joints, fast.weights, fast.R, fast.t)
    assert e_full < 0.3 * rigid, (e_full, rigid)
    assert e_fast < 1.1 * e_full, (e_fast, e_full)
    # Not the full fit under another name: the motions come from the sample.
    assert np.abs(fast.R - full.R).max() > 1e-9
    np.testing.assert_allclose(fast.weights.sum(axis=1), 1.0, atol=1e-12)
    # Every vertex, sampled or not, blends like the full fit where the full fit blends.
    agree = np.abs(fast.weights[:, 0] - full.weights[:, 0]) < 0.1
    assert agree.mean() > 0.95, agree.mean()


def test_the_fit_sample_is_fixed_bounded_and_keeps_every_part():
    vp = np.repeat(np.arange(4), [10_000, 5000, 150, 20])
    fit = _fit_sample(vp, 2000)
    assert len(fit) <= 2000 + 4 * SKIN_SAMPLE_PART_MIN and np.all(np.diff(fit) > 0)
    np.testing.assert_array_equal(np.bincount(vp[fit])[2:], [150, 20])  # small parts whole
    assert abs(np.bincount(vp[fit])[0] / np.bincount(vp[fit])[1] - 2.0) < 0.05  # large ones in proportion
    np.testing.assert_array_equal(fit, _fit_sample(vp, 2000))
    assert _fit_sample(vp, len(vp)) is None


def _one_hot(vp):
    return vp[:, None], np.ones((len(vp), 1))
