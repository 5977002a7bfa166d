"""Best rigid motion of every part in every frame, and the piecewise-rigid reconstruction error."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from . import _validate
from .rotations import closest_rotation


@dataclass(frozen=True)
class RigidityError:
    """Kavan et al. 2010 error of the piecewise-rigid approximation.

    Attributes
    ----------
    overall : float
        ``1000 * sqrt(sum ||x - x'||^2 / (3 n T)) / bbox_diagonal``.
    per_part : (K,) float64
        The same with the sum and ``n`` restricted to the part's vertices.
    """

    overall: float
    per_part: np.ndarray


def vertex_labels(V, F, labels) -> np.ndarray:
    """Part of every vertex: the part of its incident face with the largest reference area.

    Vertices on a boundary belong to several parts; one must be chosen for a per-vertex rigid
    motion. Among faces of equal area the lowest face index wins. Unreferenced vertices get -1.
    """
    F = np.asarray(F, dtype=np.int64)
    tri = np.asarray(V, dtype=np.float64)[F]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    m = len(F)
    # Rank faces by decreasing area (ties: lower index first); each vertex keeps its best rank.
    # O(m log m) on faces instead of a sort of all 3m corners.
    order = np.argsort(-area, kind="stable")
    rank = np.empty(m, dtype=np.int64)
    rank[order] = np.arange(m, dtype=np.int64)
    best = np.full(len(V), m, dtype=np.int64)
    np.minimum.at(best, F.ravel(), np.repeat(rank, 3))
    out = np.full(len(V), -1, dtype=np.int64)
    used = best < m
    out[used] = np.asarray(labels, dtype=np.int64)[order[best[used]]]
    return out


def _part_matrices(P: np.ndarray, vp: np.ndarray, K: int):
    """Sparse part-membership ``S (K, n)`` and ``W (3K, n)`` with ``W[3k + a, v] = P[v, a]``.

    ``W @ Q`` is ``sum_v p_v q_v^T`` per part, the same products summed in the same order as
    ``S @ (p q^T)``, without the ``(n, 9)`` temporary.
    """
    n = len(vp)
    use = np.flatnonzero(vp >= 0)
    S = sp.csr_matrix((np.ones(len(use)), (vp[use], use)), shape=(K, n))
    rows = (3 * vp[use, None] + np.arange(3)).ravel()
    cols = np.repeat(use, 3)
    W = sp.csr_matrix((P[use].ravel(), (rows, cols)), shape=(3 * K, n))
    return S, W


def fit_rigid_motions(frames, vertex_part, n_parts: int | None = None):
    """Least-squares rigid motion (Kabsch) of every part from the reference pose to every frame.

    Parameters
    ----------
    frames : (T, n, 3) float64
    vertex_part : (n,) int64
        Part of every vertex (``-1``: ignored).
    n_parts : int, optional

    Returns
    -------
    R : (K, T, 3, 3) float64
        Rotations (det +1) with ``x_t ~= R x_0 + t``.
    t : (K, T, 3) float64
    """
    X = np.asarray(frames, dtype=np.float64)
    vp = np.asarray(vertex_part, dtype=np.int64)
    K = int(vp.max()) + 1 if n_parts is None else int(n_parts)
    T, n, _ = X.shape
    P = X[0]
    S, W = _part_matrices(P, vp, K)
    count = np.maximum(np.asarray(S.sum(axis=1)).ravel(), 1.0)
    cP = (S @ P) / count[:, None]
    R = np.empty((K, T, 3, 3))
    trans = np.empty((K, T, 3))
    for t in range(T):
        Q = X[t]
        cQ = (S @ Q) / count[:, None]
        # H_k = sum_v (p - cP)(q - cQ)^T = sum p q^T - n cP cQ^T
        H = (W @ Q).reshape(K, 3, 3)
        H -= count[:, None, None] * cP[:, :, None] * cQ[:, None, :]
        # Kabsch: the rotation maximising trace(R H) is the closest rotation to H^T.
        Rt = closest_rotation(np.swapaxes(H, 1, 2))
        R[:, t] = Rt
        trans[:, t] = cQ - np.einsum("kab,kb->ka", Rt, cP)
    return R, trans


def rigidity_error(frames, faces, labels, *, vertex_part=None, motions=None) -> RigidityError:
    """Piecewise-rigid reconstruction error of a segmentation (Kavan et al. 2010 form).

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose.
    faces : (m, 3) int64
    labels : (m,) int64
        Part of every face.
    vertex_part : (n,) int64, optional
        :func:`vertex_labels` of ``(frames[0], faces, labels)`` if already computed.
    motions : tuple of (K, T, 3, 3) and (K, T, 3) float64, optional
        :func:`fit_rigid_motions` ``(R, t)`` for ``vertex_part`` if already computed.
        With either of these, ``labels`` must already be ``0..K-1`` numbered in order of first
        appearance (as :func:`nearrigid._validate.compact_labels` leaves them), so that their
        part numbers are the ones used here.

    Returns
    -------
    RigidityError
        ``overall = 1000 * sqrt(sum_{v,t} ||x_v^t - x'_v^t||^2 / (3 n T)) / d`` where ``x'``
        follows the best rigid motion of the vertex's part (:func:`vertex_labels`,
        :func:`fit_rigid_motions`) and ``d`` is the reference bounding-box diagonal; ``per_part``
        restricts the sum and ``n`` to a part's vertices.
    """
    X, F = _validate.as_mesh_animation(frames, faces)
    lab = _validate.as_labels(labels, len(F))
    K = int(lab.max()) + 1
    if (vertex_part is not None or motions is not None) and not np.array_equal(lab, np.asarray(labels)):
        raise _validate.InputError("labels: expected 0..K-1 in order of first appearance when vertex_part or "
                                   "motions are given (their part numbers must match)")
    vp = vertex_labels(X[0], F, lab) if vertex_part is None else np.asarray(vertex_part, dtype=np.int64)
    if vp.shape != (X.shape[1],):
        raise _validate.InputError(f"vertex_part: expected shape ({X.shape[1]},), got {vp.shape}")
    R, trans = fit_rigid_motions(X, vp, K) if motions is None else motions
    T = X.shape[0]
    if np.shape(R) != (K, T, 3, 3) or np.shape(trans) != (K, T, 3):
        raise _validate.InputError(f"motions: expected R {(K, T, 3, 3)} and t {(K, T, 3)}, got {np.shape(R)} and {np.shape(trans)}")
    use = np.flatnonzero(vp >= 0)
    part = vp[use]
    # Vertices grouped by part: one (3, 3) motion per run instead of an (n, 3, 3) gather per
    # frame. Squared residuals are accumulated per vertex in frame order as before, so every sum
    # below sees the same numbers in the same order.
    order = use[np.argsort(part, kind="stable")]
    bounds = np.searchsorted(vp[order], np.arange(K + 1))
    P = X[0, order]
    sq_sorted = np.zeros(len(order))
    for t in range(T):  # per frame keeps memory at O(n), not O(n T)
        Q = X[t, order]
        for k in range(K):
            a, b = bounds[k], bounds[k + 1]
            if a == b:
                continue
            pred = np.einsum("ab,vb->va", R[k, t], P[a:b]) + trans[k, t]
            sq_sorted[a:b] += ((Q[a:b] - pred) ** 2).sum(axis=1)
    sq = np.empty(len(use))
    sq[np.searchsorted(use, order)] = sq_sorted
    diag = float(np.linalg.norm(X[0].max(axis=0) - X[0].min(axis=0))) or 1.0
    overall = 1000.0 * np.sqrt(sq.sum() / (3 * len(use) * T)) / diag
    per_sq = np.bincount(part, weights=sq, minlength=K)
    per_n = np.maximum(np.bincount(part, minlength=K), 1)
    per_part = 1000.0 * np.sqrt(per_sq / (3 * per_n * T)) / diag
    return RigidityError(overall=float(overall), per_part=per_part)


def fit_weighted_rigid_motion(P, Q, weights):
    """Rigid motion minimising ``sum_v w_v ||R p_v + t - q_v||^2`` in every frame (weighted Kabsch).

    Parameters
    ----------
    P : (n, 3) float64
        Rest positions.
    Q : (T, n, 3) float64
        Targets in every frame.
    weights : (n,) float64
        ``w_v >= 0``, not all zero.

    Returns
    -------
    R : (T, 3, 3) float64
        Rotations (det +1).
    t : (T, 3) float64

    Notes
    -----
    The transformation step of SSDR (Le & Deng 2012, Sec. 4.2) for one bone, all frames at once:
    centre both point sets at their weighted means and take the rotation closest to the
    weighted cross-covariance, as :func:`fit_rigid_motions` does per part.
    """
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    sw = w.sum()
    cP = (w @ P) / sw
    cQ = np.matmul(w, Q) / sw  # (T, 3)
    H = np.matmul((w[:, None] * P).T, Q) - sw * cP[None, :, None] * cQ[:, None, :]
    Rt = closest_rotation(np.swapaxes(H, 1, 2))
    return Rt, cQ - Rt @ cP
