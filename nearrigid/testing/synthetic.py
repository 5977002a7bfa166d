"""Articulated animations with known rigid parts, for tests and the bundled default animation.

A shape is a small skeleton of bones, each owning a few axis-aligned boxes. The boxes are
rasterised on a voxel grid, the grid is repaired until its boundary is a closed 2-manifold, the
boundary quads become triangles and a few Taubin smoothing steps round the corners. Every vertex
belongs to exactly one bone; forward kinematics with smooth per-joint angle curves poses the mesh.

Ground truth
------------
* ``vertex_parts``: a vertex on the seam between two bones belongs to the child (the bone with the
  higher index among the voxels touching it; bones are numbered parent before child).
* ``face_parts``: the majority of the face's three vertex parts; a face whose three vertices lie in
  three different parts (only possible where three bones meet) takes the highest index.
With ``blend=0`` every vertex moves exactly rigidly with its bone, so every face whose three
vertices agree moves rigidly; only the one ring of faces along each seam stretches.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.ndimage as ndi

from .voxel_surface import boundary_triangles, repair_occupancy, taubin_smooth, umbrella_operator

logger = logging.getLogger(__name__)

SHAPES = ("two_bone", "chain", "quadruped", "biped")

#: Face count used when neither ``resolution`` nor ``target_faces`` is given.
DEFAULT_TARGET_FACES = 2000

#: Voxel budget: a 20k-face quadruped needs ~2e5 cells; this allows ~1M faces and ~0.3 GB.
_MAX_CELLS = 30_000_000


@dataclass(frozen=True)
class SyntheticAnimation:
    """An animated closed manifold mesh with its known rigid parts.

    Attributes
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the rest (reference) pose.
    faces : (m, 3) int64
        Consistently oriented, outward normals.
    face_parts : (m,) int64
        Ground-truth part of each face, ``0..K-1`` (majority of its vertices' parts).
    vertex_parts : (n,) int64
        The bone each vertex is bound to, ``0..K-1``.
    part_names : tuple of str
        ``K`` bone names, e.g. ``"torso"``, ``"leg_fl_upper"``.
    part_parents : tuple of int
        Parent bone of each bone, ``-1`` for the root; parents come before children.
    part_joints : (K, 3) float64
        Rest-pose pivot of each bone's joint with its parent (the root's: the pivot of the
        global motion). The analytic joints the known parts turn about.
    part_axes : (K, 3) float64
        Unit rotation axis of each joint.
    """

    frames: np.ndarray
    faces: np.ndarray
    face_parts: np.ndarray
    vertex_parts: np.ndarray
    part_names: tuple
    part_parents: tuple
    part_joints: np.ndarray
    part_axes: np.ndarray


class _Bone(NamedTuple):
    name: str
    parent: int
    boxes: tuple  # ((lo xyz), (hi xyz)) pairs in model units
    joint: tuple  # pivot in the rest pose (model units); the root's is the global-motion pivot
    axis: tuple   # rotation axis of the joint


# --------------------------------------------------------------------------------------------
# Skeletons (model units: x forward, y left, z up)

def _bar_skeleton(n_bones: int, length: float, half: float = 0.2) -> list:
    x0 = -0.5 * n_bones * length
    bones = []
    for b in range(n_bones):
        lo, hi = (x0 + b * length, -half, -half), (x0 + (b + 1) * length, half, half)
        joint = (0.0, 0.0, 0.0) if b == 0 else (x0 + b * length, 0.0, 0.0)
        # Alternate bending planes so a chain moves in 3-D, not only in one plane.
        axis = (0.0, 0.0, 1.0) if b % 2 == 1 or n_bones == 2 else (0.0, 1.0, 0.0)
        bones.append(_Bone(f"bone{b}", b - 1, ((lo, hi),), joint, axis))
    return bones


def _quadruped_skeleton() -> list:
    Y, Z = (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
    bones = [_Bone("torso", -1, (((-1.0, -0.35, 1.2), (1.0, 0.35, 1.75)),), (0.0, 0.0, 1.45), Z)]
    for tag, xc, yc in (("fl", 0.72, 0.22), ("fr", 0.72, -0.22), ("bl", -0.72, 0.22), ("br", -0.72, -0.22)):
        lo_xy, hi_xy = (xc - 0.12, yc - 0.12), (xc + 0.12, yc + 0.12)
        upper = len(bones)
        bones.append(_Bone(f"leg_{tag}_upper", 0, (((*lo_xy, 0.6), (*hi_xy, 1.2)),), (xc, yc, 1.2), Y))
        bones.append(_Bone(f"leg_{tag}_lower", upper, (((*lo_xy, 0.0), (*hi_xy, 0.6)),), (xc, yc, 0.6), Y))
    neck = len(bones)
    bones.append(_Bone("neck", 0, (((0.7, -0.15, 1.75), (1.0, 0.15, 2.35)),), (0.85, 0.0, 1.75), Y))
    bones.append(_Bone("head", neck, (((0.7, -0.17, 2.35), (1.45, 0.17, 2.7)),), (0.85, 0.0, 2.35), Z))
    tail = len(bones)
    bones.append(_Bone("tail_base", 0, (((-1.35, -0.1, 1.5), (-1.0, 0.1, 1.7)),), (-1.0, 0.0, 1.6), Z))
    bones.append(_Bone("tail_tip", tail, (((-1.7, -0.1, 1.5), (-1.35, 0.1, 1.7)),), (-1.35, 0.0, 1.6), Y))
    return bones


def _skeleton(shape: str, n_bones: int) -> list:
    if shape == "two_bone":
        return _bar_skeleton(2, 1.0)
    if shape == "chain":
        if not 3 <= n_bones <= 5:
            raise ValueError(f"chain: expected n_bones in 3..5, got {n_bones}")
        return _bar_skeleton(n_bones, 0.8)
    if shape == "quadruped":
        return _quadruped_skeleton()
    if shape == "biped":
        from .biped_bones import biped_bones

        return biped_bones(_Bone)
    raise ValueError(f"shape: expected one of {SHAPES}, got {shape!r}")


# --------------------------------------------------------------------------------------------
# Mesh with bone labels

def _snap(x, r: float) -> np.ndarray:
    return np.round(np.asarray(x, dtype=np.float64) * r).astype(np.int64)


def _rasterise(bones: list, r: float):
    """Occupancy and bone index per cell (later bones overwrite earlier ones), plus grid offset."""
    boxes = []
    for b, bone in enumerate(bones):
        for lo, hi in bone.boxes:
            lo_i, hi_i = _snap(lo, r), _snap(hi, r)
            hi_i = np.maximum(hi_i, lo_i + 2)  # never thinner than two cells
            boxes.append((b, lo_i, hi_i))
    lo_all = np.min([lo for _, lo, _ in boxes], axis=0) - 3
    hi_all = np.max([hi for _, _, hi in boxes], axis=0) + 3
    n_cells = int(np.prod(hi_all - lo_all))
    if n_cells > _MAX_CELLS:
        raise ValueError(f"resolution: {r:g} cells per unit needs {n_cells:,} voxels, more than the "
                         f"{_MAX_CELLS:,} allowed (about 28 gives a 20k-face quadruped)")
    cell_bone = np.full(hi_all - lo_all, -1, dtype=np.int16)
    for b, lo, hi in boxes:
        s = tuple(slice(l0, h0) for l0, h0 in zip(lo - lo_all, hi - lo_all))
        cell_bone[s] = b
    return cell_bone >= 0, cell_bone, lo_all


def _bone_mesh(bones: list, r: float, smoothing: int):
    occ0, cell_bone, offset = _rasterise(bones, r)
    occ = repair_occupancy(occ0)
    if (occ != occ0).any():
        # Cells added by the repair take the bone of the nearest original cell.
        _, idx = ndi.distance_transform_edt(cell_bone < 0, return_indices=True)
        cell_bone = cell_bone[tuple(idx)]
    cell_bone = np.where(occ, cell_bone, -1)
    ijk, F = boundary_triangles(occ)
    # A vertex takes the highest bone index among its (up to 8) surrounding cells: the child.
    P = np.pad(cell_bone, ((1, 0), (1, 0), (1, 0)), constant_values=-1)
    vparts = np.full(len(ijk), -1, dtype=np.int64)
    for c in range(8):
        a, b, d = c >> 2 & 1, c >> 1 & 1, c & 1
        vparts = np.maximum(vparts, P[ijk[:, 0] + a, ijk[:, 1] + b, ijk[:, 2] + d])
    V = (ijk + offset).astype(np.float64) / r
    if smoothing:
        V = taubin_smooth(V, F, smoothing)
    return V, F, vparts


def majority_face_parts(faces, vertex_parts) -> np.ndarray:
    """Part of each face from its vertices' parts.

    Parameters
    ----------
    faces : (m, 3) int64
    vertex_parts : (n,) int64

    Returns
    -------
    (m,) int64
        The part shared by at least two of the face's vertices; if all three differ, the highest.
    """
    p = np.sort(np.asarray(vertex_parts, dtype=np.int64)[np.asarray(faces, dtype=np.int64)], axis=1)
    # Sorted triple: the middle one is the majority whenever a majority exists.
    return np.where((p[:, 0] == p[:, 1]) | (p[:, 1] == p[:, 2]), p[:, 1], p[:, 2])


def _face_count(bones: list, r: float) -> int:
    occ = repair_occupancy(_rasterise(bones, r)[0])
    return 2 * sum(int((np.diff(occ.astype(np.int8), axis=d) != 0).sum()) for d in range(3))


def resolution_for_faces(shape: str = "quadruped", target_faces: int = DEFAULT_TARGET_FACES, n_bones: int = 4) -> float:
    """Voxel cells per model unit that give roughly ``target_faces`` faces.

    The quadruped lands within ~3% of the target; the thin bars of ``"two_bone"`` and ``"chain"``
    within ~20%, because their cross-section snaps to whole cells and the count jumps with it.

    Parameters
    ----------
    shape : {"two_bone", "chain", "quadruped"}
    target_faces : int
    n_bones : int
        Only for ``"chain"``.

    Returns
    -------
    float
    """
    if target_faces < 100:
        raise ValueError(f"target_faces: expected at least 100, got {target_faces}")
    bones = _skeleton(shape, n_bones)
    tol = 0.02 * target_faces
    r, best = 10.0, (np.inf, 10.0)
    for _ in range(5):  # face count ~ r^2: a few steps on sqrt get close ...
        f = _face_count(bones, r)
        best = min(best, (abs(f - target_faces), r))
        if best[0] <= tol:
            return float(best[1])
        r *= np.sqrt(target_faces / f)
    # ... but snapping thin boxes to whole cells makes the count jump: scan around the best.
    r0 = best[1]
    for r in r0 * (1 + 0.015 * np.arange(-8, 9)):
        best = min(best, (abs(_face_count(bones, r) - target_faces), r))
    return float(best[1])


# --------------------------------------------------------------------------------------------
# Skinning and forward kinematics

def _rotations(axis, angles: np.ndarray) -> np.ndarray:
    """Rodrigues: ``(T, 3, 3)`` rotations by ``angles (T,)`` radians about unit ``axis``."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def _forward_kinematics(bones, angles, root_R, root_t):
    """World transforms ``R (T, B, 3, 3)``, ``t (T, B, 3)``: x -> R x + t in rest coordinates."""
    T, B = angles.shape
    R = np.empty((T, B, 3, 3))
    t = np.empty((T, B, 3))
    for b, bone in enumerate(bones):  # loop over bones (<= 13), parents first
        j = np.asarray(bone.joint, dtype=np.float64)
        Rl = _rotations(bone.axis, angles[:, b])
        tl = j - Rl @ j
        PR, pt = (root_R, root_t) if bone.parent < 0 else (R[:, bone.parent], t[:, bone.parent])
        R[:, b] = PR @ Rl
        t[:, b] = np.einsum("tij,tj->ti", PR, tl) + pt
    return R, t


def _skin_weights(V, F, vparts, n_bones: int, blend: float) -> np.ndarray:
    """One-hot weights diffused over the mesh: ``ceil((blend / mean edge)^2)`` averaging steps.

    A step edge spreads to a profile with a width (standard deviation) of about ``blend``;
    vertices farther than that many edge rings from a seam keep exactly one-hot weights.
    """
    W = np.zeros((len(V), n_bones))
    W[np.arange(len(V)), vparts] = 1.0
    if blend > 0:
        edge = np.linalg.norm(V[F[:, 1]] - V[F[:, 0]], axis=1).mean()
        # Averaging diffuses a step over ~sqrt(steps) edges.
        steps = int(min(np.ceil((blend / edge) ** 2), 10_000))
        A = umbrella_operator(F, len(V))
        for _ in range(steps):
            W = 0.5 * W + 0.5 * (A @ W)
    return W


def _pose(V, W, R, t) -> np.ndarray:
    """Linear blend skinning of rest vertices ``V`` with weights ``W (n, B)``."""
    T = R.shape[0]
    X = np.zeros((T, len(V), 3))
    for b in range(W.shape[1]):
        idx = np.flatnonzero(W[:, b])
        if idx.size:
            Y = np.einsum("tij,nj->tni", R[:, b], V[idx]) + t[:, b, None, :]
            X[:, idx] += W[idx, b][None, :, None] * Y
    X[0] = V  # exact rest pose even when blended weights sum to 1 only up to round-off
    return X


def _global_motion(rng, s, pivot, extent):
    """Smooth rigid root motion that is the identity at s = 0: yaw, a forward walk and a bob."""
    yaw = np.deg2rad(rng.uniform(15, 35)) * np.sin(np.pi * s)
    R = _rotations((0.0, 0.0, 1.0), yaw)
    shift = np.stack([0.3 * extent * s, 0.05 * extent * np.sin(np.pi * s),
                      0.03 * extent * np.sin(4 * np.pi * s)], axis=1)
    return R, pivot - R @ pivot + shift


def _build(bones, n_frames, resolution, blend, smoothing, angles, root_R, root_t, shape):
    mesh_V, mesh_F, vparts = _bone_mesh(bones, resolution, smoothing)
    W = _skin_weights(mesh_V, mesh_F, vparts, len(bones), blend)
    R, t = _forward_kinematics(bones, angles, root_R, root_t)
    frames = _pose(mesh_V, W, R, t)
    logger.debug("synthetic %s: %d vertices, %d faces, %d frames, resolution %.3g",
                 shape, len(mesh_V), len(mesh_F), n_frames, resolution)
    return SyntheticAnimation(
        frames=np.ascontiguousarray(frames),
        faces=mesh_F,
        face_parts=majority_face_parts(mesh_F, vparts),
        vertex_parts=vparts,
        part_names=tuple(b.name for b in bones),
        part_parents=tuple(int(b.parent) for b in bones),
        part_joints=np.array([b.joint for b in bones], dtype=np.float64),
        part_axes=np.array([np.asarray(b.axis) / np.linalg.norm(b.axis) for b in bones], dtype=np.float64),
    )


def _check_common(n_frames, resolution, target_faces, blend, smoothing, shape, n_bones):
    if int(n_frames) != n_frames or n_frames < 2:
        raise ValueError(f"n_frames: expected an integer >= 2 (rest pose + one), got {n_frames}")
    if blend < 0 or not np.isfinite(blend):
        raise ValueError(f"blend: expected a finite width >= 0, got {blend}")
    if smoothing < 0:
        raise ValueError(f"smoothing: expected >= 0 iterations, got {smoothing}")
    if resolution is not None and target_faces is not None:
        raise ValueError("give either resolution or target_faces, not both")
    if resolution is None:
        return resolution_for_faces(shape, DEFAULT_TARGET_FACES if target_faces is None else target_faces, n_bones)
    if not resolution > 0:
        raise ValueError(f"resolution: expected voxel cells per model unit > 0, got {resolution}")
    return float(resolution)


def articulated_animation(shape: str = "quadruped", n_frames: int = 20, resolution: float | None = None,
                          target_faces: int | None = None, blend: float = 0.0, seed: int = 0,
                          global_motion: bool = True, n_bones: int = 4, smoothing: int = 4) -> SyntheticAnimation:
    """Animated articulated shape with known rigid parts.

    Parameters
    ----------
    shape : {"two_bone", "chain", "quadruped", "biped"}
        ``"two_bone"``: a 2 x 0.4 x 0.4 bar bent in the middle; ``"chain"``: ``n_bones`` bars of
        length 0.8 in a row; ``"quadruped"``: torso, four two-segment legs, neck, head and a
        two-segment tail (13 parts, about 3.4 units long); ``"biped"``: three torso patches,
        neck, head, two-segment arms and three-segment legs (15 parts, :mod:`.biped`).
    n_frames : int
        ``T >= 2``; frame 0 is the rest pose.
    resolution : float, optional
        Voxel cells per model unit; the face count grows with its square.
    target_faces : int, optional
        Ask for roughly this many faces instead (default 2000 when neither is given).
    blend : float
        Width, in model units, of a smooth linear-blend-skinning zone around each seam (weights
        diffused over the mesh; about ``blend`` either side, exactly one-hot a little beyond);
        0 gives exactly rigid parts.
    seed : int
        Amplitudes, phases, frequencies and the root motion are drawn from ``default_rng(seed)``.
    global_motion : bool
        Add a smooth rigid motion of the root (yaw, forward walk, bob).
    n_bones : int
        Number of bones of ``"chain"`` (3..5).
    smoothing : int
        Taubin iterations that round the voxel corners.

    Returns
    -------
    SyntheticAnimation

    Notes
    -----
    Joint ``b`` turns about its fixed axis by
    ``A_b (sin(w_b s + phi_b) - sin phi_b) / (1 + |sin phi_b|)`` with ``s = t / (T - 1)``,
    ``|A_b|`` uniform in 25..65 degrees, ``w_b / 2 pi`` uniform in 0.75..1.5 cycles and
    ``phi_b`` uniform: zero at frame 0 and, since every curve covers at least 3/4 of a period,
    reaching ``|A_b|`` during the sequence.
    """
    bones = _skeleton(shape, n_bones)
    r = _check_common(n_frames, resolution, target_faces, blend, smoothing, shape, n_bones)
    rng = np.random.default_rng(seed)
    B = len(bones)
    s = np.arange(n_frames) / (n_frames - 1)
    amp = np.deg2rad(rng.uniform(25, 65, B)) * rng.choice([-1.0, 1.0], B)
    omega = 2 * np.pi * rng.uniform(0.75, 1.5, B)
    phi = rng.uniform(0, 2 * np.pi, B)
    angles = amp * (np.sin(omega * s[:, None] + phi) - np.sin(phi)) / (1 + np.abs(np.sin(phi)))
    angles[:, [b.parent < 0 for b in bones]] = 0.0  # the root has no joint
    if global_motion:
        lo = np.min([lo for b in bones for lo, _ in b.boxes], axis=0)
        hi = np.max([hi for b in bones for _, hi in b.boxes], axis=0)
        root_R, root_t = _global_motion(rng, s, np.asarray(bones[0].joint, float), float(np.max(hi - lo)))
    else:
        root_R, root_t = np.broadcast_to(np.eye(3), (n_frames, 3, 3)), np.zeros((n_frames, 3))
    return _build(bones, n_frames, r, blend, smoothing, angles, root_R, root_t, shape)


def two_bone_bend(n_frames: int = 10, resolution: float | None = None, target_faces: int | None = None,
                  angle_deg: float = 90.0, blend: float = 0.0, smoothing: int = 4) -> SyntheticAnimation:
    """A straight 2 x 0.4 x 0.4 bar bending smoothly at its middle from 0 to ``angle_deg``.

    Parameters
    ----------
    n_frames : int
        ``T >= 2``; frame 0 is the straight rest pose, frame ``T-1`` is bent by ``angle_deg``.
    resolution, target_faces, blend, smoothing
        As in :func:`articulated_animation`.
    angle_deg : float
        Final bend of the second bone (``x > 0``) about the z axis through the bar's centre.

    Returns
    -------
    SyntheticAnimation
        Two parts, ``"bone0"`` (fixed) and ``"bone1"``.
    """
    bones = _skeleton("two_bone", 2)
    r = _check_common(n_frames, resolution, target_faces, blend, smoothing, "two_bone", 2)
    s = np.arange(n_frames) / (n_frames - 1)
    angles = np.zeros((n_frames, 2))
    angles[:, 1] = np.deg2rad(angle_deg) * 0.5 * (1 - np.cos(np.pi * s))
    root_R, root_t = np.broadcast_to(np.eye(3), (n_frames, 3, 3)), np.zeros((n_frames, 3))
    return _build(bones, n_frames, r, blend, smoothing, angles, root_R, root_t, "two_bone")
