"""Best rigid motion of every part in every frame, and the piecewise-rigid reconstruction error."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from . import _validate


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
    motion. Unreferenced vertices get -1.
    """
    F = np.asarray(F, dtype=np.int64)
    tri = np.asarray(V, dtype=np.float64)[F]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    vert = F.ravel()
    face_area = np.repeat(area, 3)
    lab = np.repeat(np.asarray(labels, dtype=np.int64), 3)
    order = np.lexsort((-face_area, vert))
    vert, lab = vert[order], lab[order]
    first = np.r_[True, vert[1:] != vert[:-1]]
    out = np.full(len(V), -1, dtype=np.int64)
    out[vert[first]] = lab[first]
    return out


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
    use = vp >= 0
    S = sp.csr_matrix((np.ones(int(use.sum())), (vp[use], np.flatnonzero(use))), shape=(K, n))
    count = np.maximum(np.asarray(S.sum(axis=1)).ravel(), 1.0)
    P = X[0]
    cP = (S @ P) / count[:, None]
    R = np.empty((K, T, 3, 3))
    trans = np.empty((K, T, 3))
    for t in range(T):
        Q = X[t]
        cQ = (S @ Q) / count[:, None]
        # H_k = sum_v (p - cP)(q - cQ)^T = sum p q^T - n cP cQ^T
        H = (S @ (P[:, :, None] * Q[:, None, :]).reshape(n, 9)).reshape(K, 3, 3)
        H -= count[:, None, None] * cP[:, :, None] * cQ[:, None, :]
        U, _, Vt = np.linalg.svd(H)
        d = np.sign(np.linalg.det(np.swapaxes(Vt, 1, 2) @ np.swapaxes(U, 1, 2)))
        d[d == 0] = 1.0
        Dm = np.ones((K, 3))
        Dm[:, 2] = d
        Rt = np.swapaxes(Vt, 1, 2) @ (Dm[:, :, None] * np.swapaxes(U, 1, 2))
        R[:, t] = Rt
        trans[:, t] = cQ - np.einsum("kab,kb->ka", Rt, cP)
    return R, trans


def rigidity_error(frames, faces, labels) -> RigidityError:
    """Piecewise-rigid reconstruction error of a segmentation (Kavan et al. 2010 form).

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose.
    faces : (m, 3) int64
    labels : (m,) int64
        Part of every face.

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
    vp = vertex_labels(X[0], F, lab)
    R, trans = fit_rigid_motions(X, vp, K)
    use = np.flatnonzero(vp >= 0)
    part = vp[use]
    sq = np.zeros(len(use))
    for t in range(X.shape[0]):  # per frame keeps memory at O(n), not O(n T)
        pred = np.einsum("vab,vb->va", R[part, t], X[0, use]) + trans[part, t]
        sq += ((X[t, use] - pred) ** 2).sum(axis=1)
    diag = float(np.linalg.norm(X[0].max(axis=0) - X[0].min(axis=0))) or 1.0
    T = X.shape[0]
    overall = 1000.0 * np.sqrt(sq.sum() / (3 * len(use) * T)) / diag
    per_sq = np.bincount(part, weights=sq, minlength=K)
    per_n = np.maximum(np.bincount(part, minlength=K), 1)
    per_part = 1000.0 * np.sqrt(per_sq / (3 * per_n * T)) / diag
    return RigidityError(overall=float(overall), per_part=per_part)
