"""Pose the source's reference onto the target through the source's own rig.

The reference of a transfer through a posed source: the source's reference pose, skinned with
the smooth skin of its parts (SSDR weights fitted to the source animation), with every part's
rigid motion solved so that the skinned reference lands on the target through the triangle
correspondence. Deforming the target by the source's deformations *relative to that posed
reference* is then Sumner's transfer between two characters in the same pose, whatever pose the
target was given in.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .. import validate as _validate
from ..constants import POSE_NORMAL_PULL, POSE_SEED_FRAMES, POSE_SKIN_ITERATIONS, POSE_SWEEPS, SKIN_MIN_WEIGHT
from .deformation_transfer import _as_correspondence
from ..geometry import face_normals, fit_weighted_rigid_motions, kabsch_rotation, weighted_kabsch
from ..rigidity import fit_rigid_motions, vertex_labels

log = logging.getLogger(__name__)

__all__ = ["SourcePose", "pose_source"]


@dataclass(frozen=True, eq=False)
class SourcePose:
    """The source's reference posed onto the target.

    Attributes
    ----------
    V : (n_s, 3) float64
        The posed source reference (the source's shape in the target's pose).
    R : (K, 3, 3) float64
        Rigid motion of every part from the source reference to the target, ``x -> R x + t``.
    t : (K, 3) float64
    joints : (n_s, J) int64
        The skin the pose was solved with: influencing parts of every vertex ...
    weights : (n_s, J) float64
        ... and their weights, each row summing to 1.
    residual : float
        RMS distance between the posed source's and the target's corresponding face centroids
        (area-weighted), in the units of the meshes.
    seed_frame : int
        The source frame the pose was solved from (its shape, skinned, is the posed source).
    """

    V: np.ndarray
    R: np.ndarray
    t: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    residual: float
    seed_frame: int


def _source_skin(frames, F, labels, K):
    """Smooth skin weights of the source's parts, fitted to the source animation (SSDR)."""
    from ..rig.skeleton import part_skeleton
    from ..rig.skinning import smooth_skin

    vp = vertex_labels(frames[0], F, labels)
    R, t = fit_rigid_motions(frames, vp, K)
    if len(frames) < 2:  # nothing to fit weights to: one part per vertex
        return np.maximum(vp, 0)[:, None], np.ones((len(vp), 1))
    skin = smooth_skin(frames, vp, part_skeleton(frames[0], F, labels).adjacency, R, t, iterations=POSE_SKIN_ITERATIONS)
    return skin.joints, skin.weights


def _centroid_operator(F, faces, n):
    """``(k, n)`` sparse: row ``p`` averages the three corners of face ``faces[p]``."""
    rows = np.repeat(np.arange(len(faces)), 3)
    return sp.csr_matrix((np.full(rows.size, 1.0 / 3.0), (rows, F[faces].ravel())), shape=(len(faces), n))


def _interior_faces(V, F, labels, K) -> np.ndarray:
    """``(m,)`` bool: faces none of whose corners touches a face of another part."""
    lo = np.full(len(V), K)
    np.minimum.at(lo, F.ravel(), np.repeat(labels, 3))
    hi = np.full(len(V), -1)
    np.maximum.at(hi, F.ravel(), np.repeat(labels, 3))
    return (lo == hi)[F].all(axis=1)


def _initial_motions(Ps, Qt, a, part, interior, K):
    """Per-part Kabsch from the source centroids ``Ps`` to the target's ``Qt`` on each part's interior.

    A part with fewer than three interior pairs uses all its pairs; one with none follows the
    best rigid motion of all pairs.
    """
    w = a * interior
    count = np.bincount(part, weights=interior.astype(np.float64), minlength=K)
    w = np.where(count[part] >= 3, w, a)
    R, t, sq = fit_weighted_rigid_motions(np.stack([Ps, Qt]), part, np.arange(len(part)), w, K, residuals=True)
    R, t = R[:, 1], t[:, 1]
    empty = np.bincount(part, weights=w, minlength=K) <= 0
    if empty.any():
        R0, t0 = weighted_kabsch(Ps, Qt[None], a)
        R[empty], t[empty] = R0[0], t0[0]
    return R, t, float(sq.sum() / max(w.sum(), np.finfo(np.float64).tiny))


def _normal_motions(Vs, Fs, Vt, Ft, C, w, Ps, Qt, part, R, t):
    """Every reached part's rotation from its normals (seed -> target), translation by least squares.

    The rotation is Sec. 5's fit (Kabsch on corresponding unit face normals) with the pair weights
    ``w``; ``R``, ``t`` (the parts' Kabsch fits) are kept for parts with no weighted pair.
    """
    ns, _ = face_normals(Vs, Fs)
    nt, _ = face_normals(Vt, Ft)
    K = len(R)
    H = np.zeros((K, 3, 3))
    np.add.at(H, part, w[:, None, None] * ns[C[:, 0]][:, :, None] * nt[C[:, 1]][:, None, :])
    sw = np.bincount(part, weights=w, minlength=K)
    reached = sw > 0
    U, _, Wt = np.linalg.svd(H)  # an SVD: the polar iteration is slow to converge on a tube's nearly flat H
    D = np.ones((K, 3))
    D[:, 2] = np.sign(np.linalg.det(np.swapaxes(Wt, 1, 2) @ np.swapaxes(U, 1, 2)))
    Rn = np.where(reached[:, None, None], np.swapaxes(Wt, 1, 2) @ (D[:, :, None] * np.swapaxes(U, 1, 2)), R)
    d = Qt - np.einsum("pij,pj->pi", Rn[part], Ps)
    tn = np.stack([np.bincount(part, weights=w * d[:, i], minlength=K) for i in range(3)], axis=1)
    tn = np.where(reached[:, None], tn / np.maximum(sw, np.finfo(np.float64).tiny)[:, None], t)
    return Rn, tn


def _anchored_kabsch(p, q, w, Rn, pull):
    """Rigid motion minimising ``sum w ||R p + t - q||^2 + pull sum w |p - p_bar|^2 ||R - Rn||^2``."""
    sw = w.sum()
    cp, cq = (w @ p) / sw, (w @ q) / sw
    H = (w[:, None] * (p - cp)).T @ (q - cq)
    spread = float(w @ ((p - cp) ** 2).sum(axis=1))
    R = kabsch_rotation(H + pull * spread * Rn.T)
    return R, cq - R @ cp


def _bone_terms(A, Vs, joints, weights, K):
    """Per part: the pairs it moves, their share ``s`` of its weight and the weighted position ``p``.

    A pair's posed centroid is ``sum_j s_j (R_j p_j + t_j)``; ``s_j`` is the face's mean corner
    weight of part ``j`` and ``p_j`` the corners' ``j``-weighted mean.
    """
    n = len(Vs)
    Wm = sp.csc_matrix((weights.ravel(), (np.repeat(np.arange(n), joints.shape[1]), joints.ravel())), shape=(n, K))
    S = (A @ Wm).tocsc()
    terms = []
    for j in range(K):
        lo, hi = S.indptr[j], S.indptr[j + 1]
        rows, s = S.indices[lo:hi], S.data[lo:hi]
        keep = s > SKIN_MIN_WEIGHT
        rows, s = rows[keep], s[keep]
        wj = Wm[:, j].toarray().ravel()
        p = (A[rows] @ (wj[:, None] * Vs)) / s[:, None]
        terms.append((rows, s, p))
    return terms


def _solve_bones(terms, Qt, a, R, t, sweeps, pull=0.0):
    """Block-coordinate least squares of the part motions, one part at a time (SSDR's bone step).

    Each part's rotation is pulled toward its start ``R`` with weight ``pull[j]`` (:func:`_anchored_kabsch`).
    """
    pull = np.broadcast_to(np.asarray(pull, dtype=np.float64), (len(R),))
    Rn = R.copy()
    Y = np.zeros_like(Qt)
    for j, (rows, s, p) in enumerate(terms):
        Y[rows] += s[:, None] * (p @ R[j].T + t[j])
    for _ in range(int(sweeps)):
        for j, (rows, s, p) in enumerate(terms):
            if len(rows) < 3:
                continue
            own = s[:, None] * (p @ R[j].T + t[j])
            r = Qt[rows] - Y[rows] + own
            R[j], t[j] = _anchored_kabsch(p, r / s[:, None], a[rows] * s * s, Rn[j], pull[j])
            Y[rows] += s[:, None] * (p @ R[j].T + t[j]) - own
    return R, t, Y


def pose_source(source_frames, source_F, target_V, target_F, correspondence, source_labels, *,
                sweeps: int = POSE_SWEEPS, seed: bool = False, pull: float = POSE_NORMAL_PULL) -> SourcePose:
    """Pose the source's reference onto the target with the source's smooth skin (least squares).

    Parameters
    ----------
    source_frames : (T, n_s, 3) float64
        The source animation; ``source_frames[0]`` is its reference, the skin weights are fitted
        to all frames, and one of them may seed the pose (``seed``).
    source_F : (m_s, 3) int64
    target_V : (n_t, 3) float64
        The target in the pose to reach.
    target_F : (m_t, 3) int64
    correspondence : (k, 2) int64
        (source_face, target_face) pairs; corresponding face centroids are the fitted points,
        weighted by the target face's area.
    source_labels : (m_s,) int64
        The source's parts ``0..K-1``, each used: the bones of the skin (part ``j`` is ``R[j]``).
    sweeps : int
        Passes of the joint solve over all parts.
    seed : bool
        Solve from the source frame (of up to ``POSE_SEED_FRAMES`` spread over the animation)
        whose parts fit the target best, rigidly part by part, instead of from the reference:
        a frame near the target's pose brings its own pose-dependent shape (bulges, folds).
    pull : float
        Weight of every part's rotation's pull toward the rotation its normals give
        (``POSE_NORMAL_PULL``; 0 fits the positions alone).

    Returns
    -------
    SourcePose

    Notes
    -----
    The skin is Le & Deng's SSDR fitted to the source animation with the parts as bones
    (:func:`nearrigid.rig.skinning.smooth_skin`): the blend that best explains how the source
    itself deforms. The pose solves

    ``min_{R_j, t_j} sum_p a_p || sum_j w_pj (R_j c^s_p + t_j) - c^t_p ||^2``

    ``+ pull sum_j s_j ||R_j - N_j||^2``

    over rotations ``R_j`` (``c`` face centroids of the pair ``p``, ``a_p`` the target face's
    area, ``w_pj`` the skin weights, ``N_j`` the rotation that takes part ``j``'s face normals
    onto the target's, Sec. 5's fit on the part's interior, and
    ``s_j`` the part's weighted spread about its centroid). The seed frame is the one whose
    parts' Kabsch fits on their interiors (faces none of whose corners touch another part) land
    closest; the solve starts from ``N_j`` with least-squares translations, then goes part by
    part with the others fixed, each step a weighted Kabsch on the residual (Le & Deng 2012,
    Sec. 4.2) with the pull added to the cross-covariance, which never raises the objective.
    Without the pull a target of other proportions turns parts far from their normals'
    rotation to absorb the difference (see ``POSE_NORMAL_PULL``).
    """
    X = _validate.as_frames(source_frames, "source_frames", min_frames=1)
    Fs = _validate.as_faces(source_F, X.shape[1], "source_F")
    Vt = _validate.as_vertices(target_V, "target_V")
    Ft = _validate.as_faces(target_F, len(Vt), "target_F")
    labels = _validate.as_part_labels(source_labels, len(Fs), "source_labels")
    C = _as_correspondence(correspondence, len(Fs), len(Ft))
    K = int(labels.max()) + 1
    A = _centroid_operator(Fs, C[:, 0], X.shape[1])
    tri = Vt[Ft[C[:, 1]]]
    Qt = tri.mean(axis=1)
    a = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    a = a / max(a.mean(), np.finfo(np.float64).tiny)
    part = labels[C[:, 0]]
    interior = _interior_faces(X[0], Fs, labels, K)[C[:, 0]]
    candidates = np.unique(np.linspace(0, len(X) - 1, min(len(X), POSE_SEED_FRAMES)).round().astype(np.int64))
    if not seed:
        candidates = candidates[:1]
    fits = [_initial_motions(A @ X[f], Qt, a, part, interior, K) for f in candidates]
    f = int(candidates[int(np.argmin([fit[2] for fit in fits]))])
    R, t, _ = fits[int(np.searchsorted(candidates, f))]
    Vs = X[f]
    inside = np.bincount(part, weights=interior.astype(np.float64), minlength=K) >= 3
    # Normals only on parts with an interior: a part that is all seam has its faces stretched across joints.
    R, t = _normal_motions(Vs, Fs, Vt, Ft, C, a * interior * inside[part], A @ Vs, Qt, part, R, t)
    joints, weights = _source_skin(X, Fs, labels, K)
    R, t, Y = _solve_bones(_bone_terms(A, Vs, joints, weights, K), Qt, a, R, t, sweeps, pull * inside)
    residual = float(np.sqrt((a * ((Y - Qt) ** 2).sum(axis=1)).sum() / a.sum()))
    posed = np.einsum("vj,vjab,vb->va", weights, R[joints], Vs) + np.einsum("vj,vja->va", weights, t[joints])
    log.info("pose_source: %d parts posed onto the target from source frame %d, residual %.4g (RMS over %d pairs)",
             K, f, residual, len(C))
    return SourcePose(V=posed, R=R, t=t, joints=joints, weights=weights, residual=residual, seed_frame=f)
