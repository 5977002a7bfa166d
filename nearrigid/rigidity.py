"""Best rigid motion of every part in every frame, and the piecewise-rigid reconstruction error."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import validate as _validate
from .constants import AREA_TIE_RTOL, PARALLEL_RESIDUAL_VERTICES
from .geometry import face_areas, fit_weighted_rigid_motions
from .unit_frame import unit_frame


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


def bbox_diagonal(V) -> float:
    """Length of the bounding-box diagonal of ``V (n, 3)`` (1.0 for a point): the error's unit."""
    V = np.asarray(V, dtype=np.float64)
    return float(np.linalg.norm(V.max(axis=0) - V.min(axis=0))) or 1.0


def per_mille_rms(sq, n_vertices, n_frames: int, diag: float):
    """``1000 x RMS / diag`` of summed squared residuals ``sq`` over ``n_vertices`` x ``n_frames`` points.

    The Kavan et al. 2010 form every rigidity and skinning error reports (scalars or arrays).
    """
    return 1000.0 * np.sqrt(sq / (3 * n_vertices * n_frames)) / diag


def vertex_shares(F, n_vertices: int) -> np.ndarray:
    """``(m,)``: every face's share of the vertices, ``sum_corners 1 / (faces at the corner)``."""
    deg = np.bincount(F.ravel(), minlength=n_vertices).astype(np.float64)
    return (1.0 / deg[F]).sum(axis=1)


def unit_face_areas(V, F) -> np.ndarray:
    """``(m,)`` face areas in the unit frame of ``V`` (:func:`nearrigid.unit_frame.unit_frame`): what :func:`vertex_labels` compares."""
    return face_areas(unit_frame(V).to_unit(np.asarray(V, dtype=np.float64)), F)


def vertex_labels(V, F, labels, *, area=None) -> np.ndarray:
    """Part of every vertex: the part holding most of its incident reference area.

    Parameters
    ----------
    V : (n, 3) float64
        Reference pose.
    F : (m, 3) int64
    labels : (m,) int64
        Part of every face.
    area : (m,) float64, optional
        :func:`unit_face_areas` of ``(V, F)`` if already computed (a caller labelling many times).

    Returns
    -------
    (n,) int64
        For every vertex the part whose incident faces have the largest total area; ties (sums
        within ``AREA_TIE_RTOL`` of the largest face area, so that round-off does not decide,
        and vertices touched only by zero-area faces) go to the lowest part number.
        Unreferenced vertices get ``-1``.

    Notes
    -----
    Vertices on a boundary belong to several parts; a per-vertex rigid motion (the Kavan et al.
    2010 error, :func:`rigidity_error`) must pick one. Summed area, not the single largest face,
    so that the choice does not depend on how the boundary is triangulated. Areas are measured
    in the unit frame of ``V`` (:func:`nearrigid.unit_frame.unit_frame`): any finite units work,
    and the same mesh in other units gets the same parts.
    """
    F = np.asarray(F, dtype=np.int64)
    lab = np.asarray(labels, dtype=np.int64)
    V = np.asarray(V, dtype=np.float64)
    area = unit_face_areas(V, F) if area is None else np.asarray(area, dtype=np.float64)
    n = len(V)
    corner_v = F.ravel()
    corner_l = np.repeat(lab, 3)
    lo = np.full(n, np.iinfo(np.int64).max)
    hi = np.full(n, -1, dtype=np.int64)
    np.minimum.at(lo, corner_v, corner_l)
    np.maximum.at(hi, corner_v, corner_l)
    out = np.where(hi >= 0, lo, -1)
    # Only vertices touching two or more parts need the area sums: sort just their corners.
    mixed = lo < hi
    if mixed.any():
        sel = np.flatnonzero(mixed[corner_v])
        cv, cl, ca = corner_v[sel], corner_l[sel], np.repeat(area, 3)[sel]
        order = np.lexsort((cl, cv))
        cv, cl, ca = cv[order], cl[order], ca[order]
        start = np.flatnonzero(np.r_[True, (cv[1:] != cv[:-1]) | (cl[1:] != cl[:-1])])
        pv, pl, pa = cv[start], cl[start], np.add.reduceat(ca, start)
        top = area.max()
        if top > 0:  # equal sums of a regular grid differ by round-off, which must not decide
            pa = np.round(pa / (top * AREA_TIE_RTOL))
        # Per vertex: largest summed area first, then lowest part; first of each vertex wins.
        best = np.lexsort((pl, -pa, pv))
        pv, pl = pv[best], pl[best]
        first = np.r_[True, pv[1:] != pv[:-1]]
        out[pv[first]] = pl[first]
    return out


def pair_members(item_part, pairs, n_parts: int):
    """Membership entries of both parts of every pair: ``(pair_of, item_of)``, each ``(N,)`` int64.

    ``item_part (n_items,)`` is the part of every item (vertex or face), ``0..n_parts-1``;
    ``pairs (P, 2)`` lists parts. Item ``item_of[e]`` belongs to pair ``pair_of[e]``: the union
    of the two parts, ready for one :func:`nearrigid.geometry.fit_weighted_rigid_motions` call over all pairs.
    """
    item_part = np.asarray(item_part)
    order = np.argsort(item_part, kind="stable")
    start = np.searchsorted(item_part[order], np.arange(n_parts + 1))
    size = np.diff(start)
    pair_of, item_of = [], []
    for side in (0, 1):
        k = pairs[:, side]
        n = size[k]
        offset = np.repeat(start[k] - np.concatenate([[0], np.cumsum(n)[:-1]]), n)
        pair_of.append(np.repeat(np.arange(len(pairs)), n))
        item_of.append(order[offset + np.arange(n.sum())])
    return np.concatenate(pair_of), np.concatenate(item_of)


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
        In the units of ``frames``.

    Notes
    -----
    Fitted in the unit frame of ``frames[0]`` (:func:`nearrigid.unit_frame.unit_frame`): the
    cross-covariances are sums of products of coordinates, which overflow at 1e160 and
    underflow at 1e-160.
    """
    X = np.asarray(frames, dtype=np.float64)
    frame = unit_frame(X[0])
    R, t = _fit_rigid_motions(frame.to_unit(X), np.asarray(vertex_part, dtype=np.int64), n_parts)
    return R, frame.translations_from_unit(R, t)


def _fit_rigid_motions(X, vp, n_parts):
    """:func:`fit_rigid_motions` in the coordinates given."""
    K = int(vp.max()) + 1 if n_parts is None else int(n_parts)
    use = np.flatnonzero(vp >= 0)
    return fit_weighted_rigid_motions(X, vp[use], use, np.ones(len(use)), K)


def piecewise_rigid_error(frames, vertex_part, n_parts: int | None = None, *, motions=None) -> RigidityError:
    """Error of the model in which every vertex follows its part's best rigid motion.

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose.
    vertex_part : (n,) int64
        Part of every vertex in ``0..K-1`` (``-1``: not counted), e.g. :func:`vertex_labels` of a
        face segmentation or the bone of every vertex of a rigid skin.
    motions : tuple of (K, T, 3, 3) and (K, T, 3) float64, optional
        :func:`fit_rigid_motions` ``(R, t)`` for ``vertex_part`` if already computed.

    Returns
    -------
    RigidityError
        ``overall = 1000 * sqrt(sum_{v,t} ||x_v^t - x'_v^t||^2 / (3 n T)) / d``, ``x'_v^t`` the
        vertex moved by its part's motion, ``n`` the counted vertices, ``d`` the reference
        bounding-box diagonal; ``per_part`` restricts the sum and ``n`` to a part's vertices.

    Notes
    -----
    The Kavan et al. 2010 form (their Eq. 11 scaled by 1000 / d), the figure skinning papers
    report. It is independent of the tessellation only through the vertex density, so compare
    models on the same mesh.
    """
    return _piecewise_rigid_error(_validate.as_frames(frames), vertex_part, n_parts, motions)


def _piecewise_rigid_error(X, vertex_part, n_parts, motions) -> RigidityError:
    """:func:`piecewise_rigid_error` of frames ``X`` already validated (:func:`nearrigid.validate.as_frames`)."""
    vp = np.asarray(vertex_part)
    if vp.shape != (X.shape[1],) or not np.issubdtype(vp.dtype, np.integer):
        raise _validate.InputError(f"vertex_part: expected shape ({X.shape[1]},) integers, got {vp.shape} {vp.dtype}")
    vp = vp.astype(np.int64, copy=False)
    use = np.flatnonzero(vp >= 0)
    if len(use) == 0:
        raise _validate.InputError("vertex_part: no vertex belongs to a part")
    K = int(vp.max()) + 1 if n_parts is None else int(n_parts)
    if vp.max() >= K:
        raise _validate.InputError(f"vertex_part: expected parts below n_parts = {K}, got {int(vp.max())}")
    T = X.shape[0]
    R, trans = fit_rigid_motions(X, vp, K) if motions is None else motions
    if np.shape(R) != (K, T, 3, 3) or np.shape(trans) != (K, T, 3):
        raise _validate.InputError(f"motions: expected R {(K, T, 3, 3)} and t {(K, T, 3)}, got {np.shape(R)} and {np.shape(trans)}")
    # Residuals in the unit frame of the reference: the same ratio to the diagonal, no overflow.
    # Fitted motions take the same path as given ones (input units, then back), so passing
    # fit_rigid_motions' result gives exactly the same error.
    frame = unit_frame(X[0])
    X = frame.to_unit(X)
    trans = frame.translations_to_unit(R, trans)
    part = vp[use]
    # Vertices grouped by part: one (3, 3) motion per run instead of an (n, 3, 3) gather per
    # frame. Squared residuals are accumulated per vertex in frame order.
    order = use[np.argsort(part, kind="stable")]
    bounds = np.searchsorted(vp[order], np.arange(K + 1))
    sq_sorted = _sorted_residuals(X, order, bounds, R, trans)
    sq = np.empty(len(use))
    sq[np.searchsorted(use, order)] = sq_sorted
    diag = bbox_diagonal(X[0])
    overall = per_mille_rms(sq.sum(), len(use), T, diag)
    per_sq = np.bincount(part, weights=sq, minlength=K)
    per_n = np.maximum(np.bincount(part, minlength=K), 1)
    per_part = per_mille_rms(per_sq, per_n, T, diag)
    return RigidityError(overall=float(overall), per_part=per_part)


def _sorted_residuals(X, order, bounds, R, trans) -> np.ndarray:
    """``sum_t ||x_v^t - (R_k x_v^0 + t_k)||^2`` of the vertices ``order`` grouped by part (part ``k`` at ``bounds[k]:bounds[k + 1]``).

    One ``(3, 3)`` motion per part and frame instead of an ``(n, 3, 3)`` gather; every vertex's
    squares are added in frame order. On a large mesh the parts are split into two runs of about
    half the vertices each, summed on two threads (numpy releases the GIL in the products): each
    vertex is computed by the same operations either way, so the sums are the same bit for bit.
    """
    from .rotations import _threads

    K, T = len(bounds) - 1, X.shape[0]
    sq = np.zeros(len(order))

    def run(k0: int, k1: int) -> None:
        lo, hi = bounds[k0], bounds[k1]
        P = X[0, order[lo:hi]]
        Q = np.empty((hi - lo, 3))
        for t in range(T):  # per frame keeps memory at O(n), not O(n T)
            np.take(X[t], order[lo:hi], axis=0, out=Q, mode="clip")  # X[t, order]; "clip" (indices valid) skips a buffered copy
            for k in range(k0, k1):
                a, b = bounds[k] - lo, bounds[k + 1] - lo
                if a == b:
                    continue
                d = np.einsum("ab,vb->va", R[k, t], P[a:b]) + trans[k, t]
                np.subtract(Q[a:b], d, out=d)
                d *= d
                # The sum over the 3 coordinates column by column: the order of .sum(axis=1), without
                # its slow reduction over an axis of length 3.
                sq[lo + a:lo + b] += d[:, 0] + d[:, 1] + d[:, 2]

    split = int(np.clip(np.searchsorted(bounds, len(order) / 2), 1, K))
    if split < K and len(order) >= PARALLEL_RESIDUAL_VERTICES and _threads(2) > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(2) as pool:
            for done in [pool.submit(run, 0, split), pool.submit(run, split, K)]:
                done.result()
    else:
        run(0, K)
    return sq


def rigidity_error(frames, faces, labels, *, vertex_part=None, motions=None) -> RigidityError:
    """Piecewise-rigid reconstruction error of a face segmentation (Kavan et al. 2010 form).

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
        appearance (as :func:`nearrigid.validate.compact_labels` leaves them), so that their
        part numbers are the ones used here.

    Returns
    -------
    RigidityError
        :func:`piecewise_rigid_error` with every vertex in the part holding most of its
        incident area (:func:`vertex_labels`); ``per_part`` has one entry per face part.

    Notes
    -----
    Each vertex follows the best rigid motion (Kabsch, :func:`fit_rigid_motions`) of its part;
    ``1000 * RMS / bbox diagonal`` as in Kavan et al. 2010, so that a segmentation and a rigid
    skin (one bone per vertex) are compared by the same figure.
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
    return _piecewise_rigid_error(X, vp, K, motions)  # X validated above
