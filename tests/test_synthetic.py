"""Synthetic articulated animations: clean closed manifolds whose known parts move rigidly."""

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from nearrigid.paper.gradients import deformation_gradients, degenerate_faces
from nearrigid.testing.synthetic import (
    SHAPES,
    SyntheticAnimation,
    articulated_animation,
    majority_face_parts,
    resolution_for_faces,
    two_bone_bend,
)
from nearrigid.testing.voxel_surface import voxel_surface


# ----------------------------------------------------------------------------- helpers

def kabsch(P, Q):
    """Best rotation R and translation t with Q ~ P R^T + t, and the max residual."""
    cp, cq = P.mean(0), Q.mean(0)
    U, _, Wt = np.linalg.svd((P - cp).T @ (Q - cq))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Wt))])
    R = (U @ D @ Wt).T
    t = cq - cp @ R.T
    return R, t, np.linalg.norm(P @ R.T + t - Q, axis=1).max()


def rotation_angle_deg(R):
    return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def surface_facts(V, F):
    """Edge use counts, orientation, vertex-manifoldness, components, Euler characteristic."""
    n = len(V)
    half = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    und, counts = np.unique(np.sort(half, axis=1), axis=0, return_counts=True)
    oriented = len(np.unique(half, axis=0)) == len(half)
    # Wedges (face, corner) around one vertex are linked through the faces' shared edges; a
    # manifold vertex has a single fan, so there are exactly as many wedge groups as vertices.
    m = len(F)
    face = np.tile(np.arange(m), 3)
    corner_a = np.repeat([0, 1, 2], m)
    corner_b = np.repeat([1, 2, 0], m)
    key = {tuple(e): i for i, e in enumerate(half)}
    twin = np.array([key.get((b, a), -1) for a, b in half])
    ok = twin >= 0
    g_face = face[twin[ok]]
    # In the twin face, our vertex a sits at the twin's second corner and b at its first.
    wa, wb = 3 * face[ok] + corner_a[ok], 3 * face[ok] + corner_b[ok]
    ta = 3 * g_face + corner_b[twin[ok]]
    tb = 3 * g_face + corner_a[twin[ok]]
    rows, cols = np.concatenate([wa, wb]), np.concatenate([ta, tb])
    W = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(3 * m, 3 * m))
    n_fans = connected_components(W, directed=False)[0]
    A = sp.coo_matrix((np.ones(len(und)), (und[:, 0], und[:, 1])), shape=(n, n))
    return dict(
        edges_twice=bool(np.all(counts == 2)),
        oriented=oriented,
        fans=n_fans,
        used=len(np.unique(F)),
        components=connected_components(A, directed=False)[0],
        euler=n - len(und) + m,
        distinct_positions=len(np.unique(V, axis=0)),
        volume=np.einsum("ij,ij->", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])) / 6,
    )


def assert_clean_closed_manifold(V, F, genus0=True):
    f = surface_facts(V, F)
    assert f["edges_twice"], "an edge is not shared by exactly two faces"
    assert f["oriented"], "faces are not consistently oriented"
    assert f["used"] == len(V), "unreferenced vertices"
    assert f["fans"] == len(V), "a vertex has more than one fan (pinched)"
    assert f["components"] == 1
    if genus0:  # every synthetic shape is a tree of boxes
        assert f["euler"] == 2
    else:
        assert f["euler"] % 2 == 0 and f["euler"] <= 2  # closed orientable surface
    assert f["distinct_positions"] == len(V), "duplicate vertex positions"
    assert f["volume"] > 0, "normals point inward"


@pytest.fixture(scope="module")
def animations():
    return {
        "two_bone": articulated_animation("two_bone", n_frames=12, target_faces=1200, seed=1),
        "chain": articulated_animation("chain", n_frames=12, target_faces=1500, seed=2, n_bones=5),
        "quadruped": articulated_animation("quadruped", n_frames=16, target_faces=2500, seed=3),
        "biped": articulated_animation("biped", n_frames=12, target_faces=4000, seed=4),
    }


# ----------------------------------------------------------------------------- mesh

@pytest.mark.parametrize("shape", SHAPES)
def test_mesh_is_clean_closed_manifold(animations, shape):
    a = animations[shape]
    assert_clean_closed_manifold(a.frames[0], a.faces)
    assert not degenerate_faces(a.frames[0], a.faces).any()
    area = np.linalg.norm(np.cross(*(a.frames[0][a.faces[:, k]] - a.frames[0][a.faces[:, 0]] for k in (1, 2))), axis=1)
    assert area.min() > 0.3 * area.mean()  # well-shaped triangles: Sumner frames stay well conditioned


def test_types_and_part_bookkeeping(animations):
    for shape, a in animations.items():
        assert isinstance(a, SyntheticAnimation)
        T, n, _ = a.frames.shape
        assert a.frames.dtype == np.float64 and a.frames.flags.c_contiguous
        assert a.faces.dtype == np.int64 and a.faces.shape[1] == 3
        assert a.face_parts.dtype == np.int64 and a.face_parts.shape == (len(a.faces),)
        assert a.vertex_parts.dtype == np.int64 and a.vertex_parts.shape == (n,)
        K = len(a.part_names)
        assert len(a.part_parents) == K
        np.testing.assert_array_equal(np.unique(a.vertex_parts), np.arange(K))
        np.testing.assert_array_equal(np.unique(a.face_parts), np.arange(K))
        assert a.part_parents[0] == -1 and all(0 <= p < b for b, p in enumerate(a.part_parents[1:], 1))
    assert len(animations["quadruped"].part_names) == 13
    assert len(animations["chain"].part_names) == 5
    assert animations["two_bone"].part_names == ("bone0", "bone1")


def test_face_parts_follow_the_majority_rule(animations):
    a = animations["quadruped"]
    vp = a.vertex_parts[a.faces]
    agree = (vp[:, 0] == vp[:, 1]) & (vp[:, 1] == vp[:, 2])
    np.testing.assert_array_equal(a.face_parts[agree], vp[agree, 0])
    # Only the one ring of faces along each seam straddles two parts.
    assert 0 < (~agree).sum() < 0.15 * len(a.faces)
    for f in np.flatnonzero(~agree):
        assert np.count_nonzero(vp[f] == a.face_parts[f]) >= 2


def test_majority_face_parts_rule_and_no_mutation():
    F = np.array([[0, 1, 2], [0, 1, 3], [3, 4, 1], [2, 3, 4]])
    parts = np.array([5, 5, 7, 7, 9])
    F0, p0 = F.copy(), parts.copy()
    # 5,5,7 -> 5; 5,5,7 -> 5; 7,9,5 all differ -> highest 9; 7,7,9 -> 7
    np.testing.assert_array_equal(majority_face_parts(F, parts), [5, 5, 9, 7])
    np.testing.assert_array_equal(F, F0)
    np.testing.assert_array_equal(parts, p0)


def test_rest_mesh_is_the_unposed_voxel_shape():
    # Without smoothing the rest vertices sit on the voxel grid, and the bar spans its boxes.
    a = articulated_animation("two_bone", n_frames=3, resolution=10.0, smoothing=0, seed=4)
    V = a.frames[0]
    np.testing.assert_allclose(V * 10.0, np.round(V * 10.0), atol=1e-12)
    np.testing.assert_allclose(V.min(0), [-1.0, -0.2, -0.2], atol=1e-12)
    np.testing.assert_allclose(V.max(0), [1.0, 0.2, 0.2], atol=1e-12)
    np.testing.assert_array_equal(a.vertex_parts, (V[:, 0] >= 0).astype(np.int64))  # seam ring x=0 -> child
    assert len(a.faces) == 2 * (4 * 20 * 4 + 2 * 4 * 4)  # 4 sides of 20x4 quads + 2 caps of 4x4


def test_frame0_is_the_rest_pose_whatever_the_motion():
    kw = dict(resolution=9.0)
    base = articulated_animation("quadruped", n_frames=5, seed=0, **kw)
    others = [
        articulated_animation("quadruped", n_frames=9, seed=7, **kw),
        articulated_animation("quadruped", n_frames=5, seed=0, global_motion=False, **kw),
        articulated_animation("quadruped", n_frames=5, seed=0, blend=0.2, **kw),
    ]
    for o in others:
        np.testing.assert_array_equal(o.frames[0], base.frames[0])
        np.testing.assert_array_equal(o.faces, base.faces)
        np.testing.assert_array_equal(o.face_parts, base.face_parts)
    bar = articulated_animation("two_bone", n_frames=4, resolution=12.0)
    np.testing.assert_array_equal(two_bone_bend(n_frames=6, resolution=12.0).frames[0], bar.frames[0])


# ----------------------------------------------------------------------------- motion

@pytest.mark.parametrize("shape", SHAPES)
def test_every_part_moves_rigidly_and_joints_really_bend(animations, shape):
    a = animations[shape]
    X = a.frames
    size = np.ptp(X[0], axis=0).max()
    K = len(a.part_names)
    Rs = np.empty((len(X), K, 3, 3))
    ts = np.empty((len(X), K, 3))
    for k in range(K):
        idx = a.vertex_parts == k
        for t in range(len(X)):
            Rs[t, k], ts[t, k], res = kabsch(X[0, idx], X[t, idx])
            assert res < 1e-10 * size, f"{a.part_names[k]} frame {t}: residual {res}"
    assert a.part_joints.shape == a.part_axes.shape == (K, 3)
    for k, p in enumerate(a.part_parents):
        if p < 0:
            continue
        rel = max(rotation_angle_deg(Rs[t, k] @ Rs[t, p].T) for t in range(len(X)))
        assert 15.0 < rel < 70.0, f"{a.part_names[k]} vs {a.part_names[p]}: max relative rotation {rel:.1f} deg"
        # The stated joint is the pivot: parent and child carry it to the same place, and the
        # child turns relative to the parent about the stated axis.
        j, axis = a.part_joints[k], a.part_axes[k]
        np.testing.assert_allclose(Rs[:, k] @ j + ts[:, k], Rs[:, p] @ j + ts[:, p], atol=1e-9 * size)
        np.testing.assert_allclose(np.einsum("tji,tjk,k->ti", Rs[:, p], Rs[:, k], axis), np.broadcast_to(axis, (len(X), 3)),
                                   atol=1e-9)
    # The root moves too (global motion), rigidly with a real rotation.
    assert max(rotation_angle_deg(R) for R in Rs[:, 0]) > 10.0


def test_no_global_motion_keeps_the_root_fixed():
    a = articulated_animation("chain", n_frames=6, resolution=10.0, global_motion=False, seed=5)
    root = a.vertex_parts == 0
    for t in range(6):
        np.testing.assert_allclose(a.frames[t, root], a.frames[0, root], atol=1e-12)
    assert np.abs(a.frames[-1] - a.frames[0]).max() > 0.1


def test_two_bone_bend_reaches_the_requested_angle():
    a = two_bone_bend(n_frames=7, target_faces=1000, angle_deg=60.0)
    X = a.frames
    for t in range(7):
        np.testing.assert_allclose(X[t, a.vertex_parts == 0], X[0, a.vertex_parts == 0], atol=1e-12)
    R, _, res = kabsch(X[0, a.vertex_parts == 1], X[-1, a.vertex_parts == 1])
    assert res < 1e-10
    c, s = np.cos(np.radians(60.0)), np.sin(np.radians(60.0))
    np.testing.assert_allclose(R, [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-10)
    # Faces inside a bone have exactly the bone's rotation as deformation gradient (Eq. 3).
    M = deformation_gradients(X, a.faces)
    inside = np.all(a.vertex_parts[a.faces] == 1, axis=1)
    np.testing.assert_allclose(M[-1, inside], np.broadcast_to(R, (inside.sum(), 3, 3)), atol=1e-9)
    # The bend is monotone: half-way frame bent by half the angle (smooth ramp).
    R3, _, _ = kabsch(X[0, a.vertex_parts == 1], X[3, a.vertex_parts == 1])
    np.testing.assert_allclose(rotation_angle_deg(R3), 30.0, atol=1e-8)


def test_blend_softens_only_the_seams():
    kw = dict(n_frames=6, target_faces=1500, seed=0)
    sharp = articulated_animation("chain", blend=0.0, **kw)
    soft = articulated_animation("chain", blend=0.15, **kw)
    np.testing.assert_array_equal(soft.vertex_parts, sharp.vertex_parts)
    X0 = soft.frames[0]
    seam = np.zeros(len(X0), dtype=bool)
    for x in (-0.8, 0.0, 0.8):  # joint planes of the 4-bone chain
        seam |= np.abs(X0[:, 0] - x) < 0.35
    assert np.abs(soft.frames[:, ~seam] - sharp.frames[:, ~seam]).max() < 1e-9
    assert np.abs(soft.frames[:, seam] - sharp.frames[:, seam]).max() > 1e-2
    res = max(kabsch(X0[soft.vertex_parts == k], soft.frames[-1][soft.vertex_parts == k])[2] for k in range(4))
    assert res > 1e-3  # parts are no longer exactly rigid


def test_determinism_by_seed():
    a = articulated_animation("quadruped", n_frames=6, resolution=8.0, seed=11)
    b = articulated_animation("quadruped", n_frames=6, resolution=8.0, seed=11)
    c = articulated_animation("quadruped", n_frames=6, resolution=8.0, seed=12)
    for name in ("frames", "faces", "face_parts", "vertex_parts"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert np.abs(a.frames[1:] - c.frames[1:]).max() > 0.05


# ----------------------------------------------------------------------------- resolution

@pytest.mark.parametrize("shape", SHAPES)
def test_face_count_follows_resolution_and_target(shape):
    m1 = len(articulated_animation(shape, n_frames=2, resolution=8.0).faces)
    m2 = len(articulated_animation(shape, n_frames=2, resolution=16.0).faces)
    assert 2.5 < m2 / m1 < 5.5  # ~ the square of the resolution (2 would be linear)
    # A bar's cross-section snaps to whole cells, so its face count moves in coarse steps.
    rtol = 0.05 if shape == "quadruped" else 0.2
    for target in (1000, 3000, 10000):
        m = len(articulated_animation(shape, n_frames=2, target_faces=target).faces)
        assert abs(m - target) < rtol * target, (target, m)
    assert resolution_for_faces(shape, 4000) > resolution_for_faces(shape, 1000)


# ----------------------------------------------------------------------------- voxels

def test_voxel_surface_single_cube_and_no_mutation():
    occ = np.zeros((3, 3, 3), dtype=bool)
    occ[1, 1, 1] = True
    before = occ.copy()
    V, F = voxel_surface(occ, cell_size=0.5)
    np.testing.assert_array_equal(occ, before)
    assert V.shape == (8, 3) and F.shape == (12, 3)
    np.testing.assert_allclose(V.min(0), [0.5, 0.5, 0.5], atol=0)
    np.testing.assert_allclose(V.max(0), [1.0, 1.0, 1.0], atol=0)
    assert_clean_closed_manifold(V, F)
    np.testing.assert_allclose(surface_facts(V, F)["volume"], 0.125, rtol=1e-12)


@pytest.mark.parametrize("case", ["edge_touch", "corner_touch", "holes_touch_at_corner", "diagonal_tunnel",
                                  "cavity", "separate_blob"])
def test_voxel_surface_repairs_bad_configurations(case):
    occ = np.zeros((8, 8, 8), dtype=bool)
    if case == "edge_touch":  # two towers on one slab, touching along a vertical edge
        occ[1:7, 1:7, 1] = True
        occ[2, 2, 2:4] = True
        occ[3, 3, 2:4] = True
    elif case == "corner_touch":  # a cube on the slab and a bridge touching it at a corner only
        occ[1:7, 1:7, 1] = True
        occ[2, 2, 2] = True
        occ[3:6, 3, 3] = True
        occ[5, 3, 2] = True
    elif case == "holes_touch_at_corner":  # a blind hole from below and one from above
        occ[1:7, 1:7, 1:7] = True
        occ[3, 3, 1:4] = False
        occ[4, 4, 4:7] = False
    elif case == "diagonal_tunnel":  # two through-holes meeting only along an edge
        occ[1:6, 1:6, 1:6] = True
        occ[5, 5, 1:6] = False
        occ[4, 4, 1:6] = False
    elif case == "cavity":
        occ[1:6, 1:6, 1:6] = True
        occ[3, 3, 3] = False
    else:
        occ[0:3, 0:3, 0:3] = True
        occ[6:8, 6:8, 6:8] = True
    V, F = voxel_surface(occ)
    assert_clean_closed_manifold(V, F, genus0=case != "corner_touch")  # the bridge makes a handle


def test_bad_parameters_raise():
    with pytest.raises(ValueError, match="shape"):
        articulated_animation("octopus")
    with pytest.raises(ValueError, match="n_frames"):
        articulated_animation("chain", n_frames=1)
    with pytest.raises(ValueError, match="n_bones"):
        articulated_animation("chain", n_bones=6)
    with pytest.raises(ValueError, match="not both"):
        articulated_animation("chain", resolution=8.0, target_faces=1000)
    with pytest.raises(ValueError, match="blend"):
        articulated_animation("chain", blend=-1.0)
    with pytest.raises(ValueError, match="voxels"):
        articulated_animation("quadruped", resolution=1000.0)
    with pytest.raises(ValueError, match="3-D"):
        voxel_surface(np.ones((2, 2), dtype=bool))
