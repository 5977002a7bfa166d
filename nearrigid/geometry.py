"""Mesh primitives shared by the whole package: face normals and areas, per-face maxima, Kabsch fits.

Each is written once here; the stages call these instead of their own cross products and
rotation fits, so a change of convention (a degenerate face's normal, a reflection's sign fix)
is made in one place.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .rotations import closest_rotation
from .validate import InputError

#: Values (8 bytes each) up to which the membership fits centre and transpose all frames at once; larger animations go frame by frame.
_FIT_BLOCK_VALUES = 8_000_000


def face_area_vectors(V, F) -> np.ndarray:
    """``(m, 3)``: ``(v1 - v0) x (v2 - v0)`` of every face, twice its area times its unit normal.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    return np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])


def face_areas(V, F) -> np.ndarray:
    """``(m,)`` float64 area of every face of ``V (n, 3)``, ``F (m, 3)``."""
    return 0.5 * np.linalg.norm(face_area_vectors(V, F), axis=1)


def face_normals(V, F) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals ``(m, 3)`` and areas ``(m,)`` of every face; a zero-area face has a zero normal.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    """
    n = face_area_vectors(V, F)
    double_area = np.linalg.norm(n, axis=1)
    return n / np.maximum(double_area, np.finfo(np.float64).tiny)[:, None], 0.5 * double_area



def vertex_normals(V, F) -> np.ndarray:
    """Unit area-weighted vertex normals.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64

    Returns
    -------
    (n, 3) float64
        The normalised sum of the area vectors of every face around a vertex; ``+z`` for a vertex
        in no face (or only in degenerate ones), so every row is a unit vector (glTF and USD ask it).
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    N = face_area_vectors(V, F)
    out = np.stack([np.bincount(F.ravel(), np.repeat(N[:, c], 3), minlength=len(V)) for c in range(3)], axis=1)
    length = np.linalg.norm(out, axis=1, keepdims=True)
    return np.where(length > 0, out / np.where(length > 0, length, 1.0), [0.0, 0.0, 1.0])

def face_max(pairs, values, n_faces: int) -> np.ndarray:
    """``(n_faces,)``: the largest of ``values (E,)`` over each face's dual edges ``pairs (E, 2)``, 0 for none.

    E.g. the paper's Fig. 2a heat map, every face's largest ``D_ij`` to a neighbour.
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    values = np.asarray(values, dtype=np.float64)
    if values.shape != (len(pairs),):
        raise InputError(f"values: expected shape ({len(pairs)},), got {values.shape}")
    out = np.zeros(n_faces)
    np.maximum.at(out, pairs[:, 0], values)
    np.maximum.at(out, pairs[:, 1], values)
    return out


def kabsch_rotation(H) -> np.ndarray:
    """Rotations ``R`` (det +1) maximising ``trace(R H)`` for a stack ``H (..., 3, 3)`` of covariances.

    Notes
    -----
    With ``H = sum w a b^T`` this is the rotation taking the ``a`` onto the ``b`` (``R a ~ b``):
    the closest rotation to ``H^T`` (Kabsch 1976; :func:`nearrigid.rotations.closest_rotation`
    holds the polar iteration and the reflection's sign fix).
    """
    return closest_rotation(np.swapaxes(np.asarray(H, dtype=np.float64), -1, -2))


def weighted_kabsch(P, Q, weights):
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
    weighted cross-covariance, as :func:`fit_weighted_rigid_motions` does per part.
    """
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    sw = w.sum()
    cP = (w @ P) / sw
    cQ = np.matmul(w, Q) / sw  # (T, 3)
    H = np.matmul((w[:, None] * P).T, Q) - sw * cP[None, :, None] * cQ[:, None, :]
    Rt = kabsch_rotation(H)
    return Rt, cQ - Rt @ cP


def frame_means(frames) -> np.ndarray:
    """``(T, 3)``: ``frames.mean(axis=1)`` of ``frames (T, n, 3)``, bit for bit, at a fifth of its cost.

    Both add the vertices in order into a zero sum and divide by ``n``; ``mean`` does it three
    values at a time (a slow inner loop on a million-vertex mesh), the einsum in one sweep.
    """
    return np.einsum("tvi->ti", np.ascontiguousarray(frames)) / frames.shape[1]


def fit_weighted_rigid_motions(frames, part, vertex, weight, n_parts: int, *, residuals: bool = False):
    """Weighted least-squares rigid motion (Kabsch) of every part, vertices shared between parts.

    Parameters
    ----------
    frames : (T, n, 3) float64
    part, vertex : (P,) int64
        Membership entries: vertex ``vertex[p]`` belongs to part ``part[p]`` ...
    weight : (P,) float64
        ... with this non-negative weight (a vertex may belong to several parts).
    n_parts : int
    residuals : bool
        Also return each part's summed squared residual.

    Returns
    -------
    R : (K, T, 3, 3) float64
        Rotations (det +1) minimising ``sum_p w_p ||R x^0_v + t - x^t_v||^2`` per part and frame.
    t : (K, T, 3) float64
    sq : (K,) float64, only with ``residuals``
        ``sum_t sum_p w_p ||R x^0_v + t - x^t_v||^2`` at the optimum, from the weighted moments:
        ``sum w |x - cx|^2 + sum w |y - cy|^2 - 2 trace(R H)`` per frame, so no per-vertex work.

    Notes
    -----
    ``H_k = sum_p w_p (x^0 - c^0)(x^t - c^t)^T``; the rotation maximising ``trace(R H)`` is
    :func:`kabsch_rotation`. Each frame is centred at its vertex mean first: the residual does
    not change, and the moments lose fewer digits to cancellation.
    """
    X = np.asarray(frames, dtype=np.float64)
    part = np.asarray(part, dtype=np.int64)
    vertex = np.asarray(vertex, dtype=np.int64)
    w = np.asarray(weight, dtype=np.float64)
    K = int(n_parts)
    used = np.flatnonzero(np.bincount(vertex, minlength=X.shape[1]))  # np.unique, 100x faster on 1e5 ints
    if 2 * len(used) < X.shape[1]:
        # A few parts of a large mesh: work on their vertices only.
        X = X[:, used]
        vertex = np.searchsorted(used, vertex)
    T, n, _ = X.shape
    P = X[0] - X[0].mean(axis=0)
    S = sp.csr_matrix((w, (part, vertex)), shape=(K, n))
    S.sum_duplicates()
    # W @ Q is sum_v w p q^T per part without an (n, 9) temporary: W[3k + a, v] = w P[v, a].
    Wm = sp.csr_matrix(((w[:, None] * P[vertex]).ravel(), ((3 * part[:, None] + np.arange(3)).ravel(), np.repeat(vertex, 3))),
                       shape=(3 * K, n))
    total = np.asarray(S.sum(axis=1)).ravel()
    count = np.maximum(total, np.finfo(np.float64).tiny)
    cP = (S @ P) / count[:, None]
    centre = frame_means(X)  # (T, 3)
    H, cQ, syy = _blocked_covariances(X, S, Wm, P, total, count, cP, centre, residuals)
    R = kabsch_rotation(H)
    trans = cQ + centre[None] - np.einsum("ktab,kb->kta", R, cP + X[0].mean(axis=0))
    if residuals:
        sxx = S @ np.einsum("va,va->v", P, P) - total * np.einsum("ka,ka->k", cP, cP)
        sq = (T * sxx + syy.sum(axis=1)) - 2.0 * np.einsum("ktab,ktba->k", R, H)
        return R, trans, np.maximum(sq, 0.0)
    return R, trans


def _blocked_covariances(X, S, Wm, P, total, count, cP, centre, residuals: bool):
    """``H (K, T, 3, 3)``, ``cQ (K, T, 3)``, ``syy (K, T)`` of :func:`fit_weighted_rigid_motions`: all frames at once, or one by one."""
    T, n, _ = X.shape
    K = S.shape[0]
    H = np.empty((K, T, 3, 3))
    cQ = np.empty((K, T, 3))
    syy = np.zeros((K, T))
    if T * 3 * n > _FIT_BLOCK_VALUES:
        # A large mesh: one frame at a time, its (n, 3) rows as they are. The same products and sums
        # per entry as the blocks below, without their transposed (n, 3b) copy of the frames.
        for t in range(T):
            Q = X[t] - centre[t]
            cQ[:, t] = (S @ Q) / count[:, None]
            H[:, t] = (Wm @ Q).reshape(K, 3, 3) - total[:, None, None] * cP[:, :, None] * cQ[:, t, None, :]
            if residuals:
                syy[:, t] = (S @ (Q * Q).sum(axis=1)) - total * np.einsum("ka,ka->k", cQ[:, t], cQ[:, t])
        return H, cQ, syy
    # Otherwise all frames at once: one sparse product for all of them (the refinement's many small fits).
    Q = np.swapaxes(X - centre[:, None, :], 0, 1).reshape(n, -1)  # (n, 3T): frame-major columns
    cq = (S @ Q).reshape(K, T, 3) / count[:, None, None]
    cQ[:] = cq
    # H_k = sum_v w (p - cP)(q - cQ)^T = sum w p q^T - W cP cQ^T
    h = (Wm @ Q).reshape(K, 3, T, 3).transpose(0, 2, 1, 3)
    H[:] = h - total[:, None, None, None] * cP[:, None, :, None] * cq[:, :, None, :]
    if residuals:
        syy[:] = (S @ (Q * Q).reshape(n, T, 3).sum(axis=2)) - total[:, None] * np.einsum("kta,kta->kt", cq, cq)
    return H, cQ, syy
