"""Linear blend skins for a part skeleton: rigid (one joint per vertex) and smooth (SSDR weights)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .. import validate as _validate
from ..constants import (SKIN_CANDIDATES, SKIN_CHUNK_BYTES, SKIN_FIT_VERTICES, SKIN_ITERATIONS, SKIN_MIN_WEIGHT,
                         SKIN_RIDGE, SKIN_SAMPLE_PART_MIN)
from ..geometry import weighted_kabsch
from ..rigidity import bbox_diagonal, per_mille_rms
from ..unit_frame import unit_frame
from .rotation_joints import joint_sweep

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Skin:
    """Joint influences of every vertex and the joint motions they were fitted with.

    Attributes
    ----------
    joints : (n, J) int64
        Influencing joints (parts) of every vertex, largest weight first; unused slots ``0``.
    weights : (n, J) float64
        ``>= 0``, each row summing to 1; unused slots ``0``.
    R : (K, T, 3, 3) float64
        World motion of every joint from the reference pose, ``x_t = R x_0 + t``.
    t : (K, T, 3) float64
    tree : nearrigid.rig.rotation_joints.JointTree or None
        The rotation-only joints (with their re-fitted pivots) the motions satisfy, if any.
    """

    joints: np.ndarray
    weights: np.ndarray
    R: np.ndarray
    t: np.ndarray
    tree: object = None


def rigid_skin(vertex_part, R, t, fallback: int = 0) -> Skin:
    """Skin that moves every vertex with its part's rigid motion (weight 1).

    Parameters
    ----------
    vertex_part : (n,) int64
        Part of every vertex (:func:`nearrigid.vertex_labels`); ``-1`` (in no face) follows
        ``fallback``.
    R : (K, T, 3, 3) float64
    t : (K, T, 3) float64
    fallback : int

    Returns
    -------
    Skin
        One influence per vertex.
    """
    vp = np.asarray(vertex_part, dtype=np.int64)
    joints = np.where(vp >= 0, vp, int(fallback))[:, None]
    return Skin(joints=joints, weights=np.ones((len(vp), 1)), R=np.asarray(R, float), t=np.asarray(t, float))


def skinning_error(frames, joints, weights, R, t, rest=None, used=None) -> float:
    """``1000 * RMS / bbox diagonal`` of a skin against the animation (the ``report.json`` measure).

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose; its bounding-box diagonal is the scale.
    joints, weights : (n, J)
    R : (K, T, 3, 3) float64
    t : (K, T, 3) float64
    rest : (n, 3) float64, optional
        Bind-pose positions the skin moves; default ``frames[0]`` (pass the stored, e.g.
        float32, ones to measure a file).
    used : (n,) bool, optional
        Vertices counted (default all); :func:`nearrigid.rigidity_error` counts the vertices in a face.

    Returns
    -------
    float
        ``1000 * sqrt(sum_{v,t} ||x_v^t - x'_v^t||^2 / (3 n T)) / d``, as
        :class:`nearrigid.RigidityError` ``overall``.
    """
    X = np.asarray(frames, dtype=np.float64)
    P = X[0] if rest is None else np.asarray(rest, dtype=np.float64)
    use = np.ones(X.shape[1], dtype=bool) if used is None else np.asarray(used, dtype=bool)
    idx = np.flatnonzero(use)
    J, W = np.asarray(joints)[idx], np.asarray(weights, dtype=np.float64)[idx]
    T = X.shape[0]
    M = np.concatenate([np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)[..., None]], axis=-1)
    P1 = np.concatenate([P[idx], np.ones((len(idx), 1))], axis=1)
    sq = 0.0
    step = max(1, SKIN_CHUNK_BYTES // (8 * 6 * T))
    for lo in range(0, len(idx), step):  # vertex chunks: O(chunk T) memory
        sl = slice(lo, lo + step)
        d = _skinned_frames(P1[sl], J[sl], W[sl], M)
        d -= (X[:, sl] if use.all() else X[:, idx[sl]]).transpose(1, 0, 2)
        sq += float(d.ravel() @ d.ravel())
    return per_mille_rms(sq, max(len(idx), 1), T, bbox_diagonal(X[0]))


# ------------------------------------------------------------------------------------ smooth


def _candidates(P: np.ndarray, vp: np.ndarray, adjacency: np.ndarray, limit: int):
    """``(n, c)`` candidate joints of every vertex and their validity mask, ``c <= limit``.

    Own part first, then the adjacent parts nearest to the vertex (distance to the part's
    closest vertex in the reference pose), so a vertex deep in a torso with twenty neighbours
    is not given twenty unknowns.
    """
    from scipy.spatial import cKDTree

    K = len(adjacency)
    n = len(vp)
    degree = adjacency.sum(axis=1)
    c = int(min(limit, 1 + degree.max())) if K > 1 else 1
    C = np.repeat(vp[:, None], c, axis=1)
    valid = np.zeros((n, c), dtype=bool)
    valid[:, 0] = True
    if c == 1:
        return C, valid
    members = np.argsort(vp, kind="stable")
    bounds = np.searchsorted(vp[members], np.arange(K + 1))
    trees = {}
    for k in range(K):  # parts and their neighbours (tens), each query vectorised over vertices
        mine = members[bounds[k]:bounds[k + 1]]
        nbrs = np.flatnonzero(adjacency[k])
        if mine.size == 0 or nbrs.size == 0:
            continue
        dist = np.full((mine.size, nbrs.size), np.inf)
        for i, l in enumerate(nbrs):
            if bounds[l] == bounds[l + 1]:
                continue
            if l not in trees:
                trees[l] = cKDTree(P[members[bounds[l]:bounds[l + 1]]])
            dist[:, i] = trees[l].query(P[mine])[0]
        take = min(c - 1, nbrs.size)
        near = np.argsort(dist, axis=1, kind="stable")[:, :take]
        C[mine, 1:1 + take] = nbrs[near]
        valid[mine, 1:1 + take] = np.isfinite(np.take_along_axis(dist, near, axis=1))
    return C, valid


def _spd_solve(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Solve ``A x = B`` for symmetric positive definite ``A (n, c, c)``, ``B (n, c, k)``.

    Cholesky written out over the small dimension ``c`` and vectorised over ``n``: numpy's
    batched ``linalg.solve`` calls LAPACK once per 9 x 9 matrix, ~100x slower here.
    """
    n, c, _ = A.shape
    L = np.zeros_like(A)
    for j in range(c):
        d = A[:, j, j] - np.einsum("vk,vk->v", L[:, j, :j], L[:, j, :j])
        L[:, j, j] = np.sqrt(np.maximum(d, np.finfo(float).tiny))
        if j + 1 < c:
            L[:, j + 1:, j] = (A[:, j + 1:, j] - np.einsum("vik,vk->vi", L[:, j + 1:, :j], L[:, j, :j])) / L[:, j, j, None]
    y = np.empty_like(B)
    for j in range(c):  # forward: L y = B
        y[:, j] = (B[:, j] - np.einsum("vk,vkr->vr", L[:, j, :j], y[:, :j])) / L[:, j, j, None]
    x = np.empty_like(B)
    for j in reversed(range(c)):  # backward: L^T x = y
        x[:, j] = (y[:, j] - np.einsum("vk,vkr->vr", L[:, j + 1:, j], x[:, j + 1:])) / L[:, j, j, None]
    return x


def _constrained_ls(G: np.ndarray, h: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Rows of ``argmin w^T G w - 2 h^T w`` with ``sum w = 1``, ``w >= 0``, ``w = 0`` off ``active``.

    Active-set descent, all rows at once: solve the equality-constrained problem on the active
    slots, drop each row's most negative weight, repeat; rows end feasible. With ``a`` the active
    indicator and ``G_A`` the active block (identity elsewhere), the equality-constrained minimum
    is ``w = G_A^-1 (h + nu a)`` with ``nu`` making ``a^T w = 1``.
    """
    n, c = h.shape
    act = active.copy()
    eye = np.eye(c)
    scale = np.maximum(np.einsum("vaa->v", G) / c, np.finfo(float).tiny)
    Greg = G + (SKIN_RIDGE * scale)[:, None, None] * eye
    w = np.zeros((n, c))
    todo = np.arange(n)
    for _ in range(c):
        if todo.size == 0:
            break
        a = act[todo].astype(np.float64)
        A = Greg[todo] * a[:, :, None] * a[:, None, :] + eye * (1.0 - a)[:, :, None]
        x = _spd_solve(A, np.stack([h[todo] * a, a], axis=2))
        gh, ga = x[..., 0], x[..., 1]
        nu = (1.0 - (a * gh).sum(axis=1)) / np.maximum((a * ga).sum(axis=1), np.finfo(float).tiny)
        sol = (gh + nu[:, None] * ga) * a
        w[todo] = sol
        neg = (sol < 0) & (a > 0)
        bad = neg.any(axis=1)
        worst = np.argmin(np.where(neg, sol, np.inf), axis=1)
        act[todo[bad], worst[bad]] = False
        todo = todo[bad]
    w = np.where(act, np.maximum(w, 0.0), 0.0)
    return w / w.sum(axis=1, keepdims=True)


def _objective(G, h, w):
    return np.einsum("va,vab,vb->v", w, G, w) - 2.0 * np.einsum("va,va->v", h, w)


def _chunk_size(c: int, T: int, K: int) -> int:
    """Vertices per chunk of the weight step: its largest temporaries stay near SKIN_CHUNK_BYTES."""
    return int(max(256, SKIN_CHUNK_BYTES // (8 * max(c * c, 16, 3 * T, 4 * K, K * K))))


def _weight_step(X, P1, C, valid, W, M, max_influences):
    """One SSDR weight update (Le & Deng 2012, Sec. 4.1) for every vertex, chunk by chunk.

    ``||sum_a w_a M_a p - x||^2`` summed over frames is a quadratic in ``w`` whose Gram matrix is
    ``p~^T (sum_t M_a^T M_b) p~``: the ``(K, K, 4, 4)`` frame sums are formed once, so a vertex
    costs one row of ``vec(p~ p~^T) (n, 16) @ (16, K^2)`` and one of ``X (n, 3T) @ M (3T, 4K)``.
    A vertex keeps its old weights when the new ones fit worse, so the step never increases the
    error.
    """
    n, T, _ = X.shape
    K = M.shape[0]
    S16 = np.einsum("itra,jtrb->abij", M, M).reshape(16, K * K)  # (4, 4, K, K) frame sums
    Mmat = M.transpose(1, 2, 0, 3).reshape(T * 3, K * 4)
    c = C.shape[1]
    chunk = _chunk_size(c, T, K)
    out = W.copy()
    for lo in range(0, n, chunk):  # vertex chunks bound the temporaries
        sl = slice(lo, min(n, lo + chunk))
        Cs, p = C[sl], P1[sl]
        pair = (Cs[:, :, None] * K + Cs[:, None, :]).reshape(len(p), c * c)
        G = np.take_along_axis((p[:, :, None] * p[:, None, :]).reshape(-1, 16) @ S16, pair, axis=1).reshape(-1, c, c)
        U = (X[sl].reshape(-1, 3 * T) @ Mmat).reshape(-1, K, 4)
        h = np.einsum("vai,vi->va", np.take_along_axis(U, Cs[:, :, None], axis=1), p)
        w = _constrained_ls(G, h, valid[sl])
        over = (w > 0).sum(axis=1) > max_influences
        if over.any():
            top = np.argsort(-w[over], axis=1)[:, :max_influences]
            keep = np.zeros((int(over.sum()), c), dtype=bool)
            np.put_along_axis(keep, top, True, axis=1)
            w[over] = _constrained_ls(G[over], h[over], keep)
        better = _objective(G, h, w) < _objective(G, h, W[sl])
        out[sl][better] = w[better]
    return out


def _skinned_frames(P1, C, W, M) -> np.ndarray:
    """``(n, T, 3)`` linear blend skinning of every frame as one sparse-dense product.

    Row ``v`` of ``Z (n, 4K)`` holds ``w_a p~_v`` in the four columns of joint ``C[v, a]``, so
    ``Z @ M (4K, 3T)`` is every frame of every vertex.
    """
    import scipy.sparse as sp

    K, T = M.shape[:2]
    n, c = C.shape
    rows = np.repeat(np.arange(n), 4 * c)
    cols = (4 * C[:, :, None] + np.arange(4)).ravel()
    vals = (W[:, :, None] * P1[:, None, :]).ravel()
    keep = vals != 0
    Z = sp.csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(n, 4 * K))
    Mmat = M.transpose(0, 3, 1, 2).reshape(4 * K, 3 * T)
    return (Z @ Mmat).reshape(n, T, 3)


def _bone_step(X, P, C, W, R, t, Y):
    """SSDR transformation update (Le & Deng 2012, Sec. 4.2): each joint in turn, all frames at once.

    Joint ``j`` is re-fitted to the residual its vertices leave for it, ``q = x - sum_{k != j}
    w_k M_k p``: ``min sum_v ||w_vj (R p_v + t) - q_v||^2`` is a Kabsch fit with weights
    ``w_vj^2`` and targets ``q_v / w_vj``. ``X`` and ``Y``, the current skinned frames, are
    vertex-major ``(n, T, 3)`` (a joint's vertices are gathered as whole rows); ``Y`` is updated
    in place.
    """
    flat = (W > SKIN_MIN_WEIGHT).ravel()
    vid = np.repeat(np.arange(len(P)), C.shape[1])[flat]
    jid = C.ravel()[flat]
    wv = W.ravel()[flat]
    order = np.argsort(jid, kind="stable")
    bounds = np.searchsorted(jid[order], np.arange(R.shape[0] + 1))
    R, t = R.copy(), t.copy()
    for j in range(R.shape[0]):  # joints (tens), each vectorised over its vertices and frames
        sel = order[bounds[j]:bounds[j + 1]]
        if sel.size < 3:
            continue
        v, w = vid[sel], wv[sel]
        Pj = P[v]
        old = np.matmul(Pj, np.swapaxes(R[j], 1, 2)) + t[j][:, None, :]
        q = (X[v] - Y[v]).transpose(1, 0, 2) + w[None, :, None] * old
        Rj, tj = weighted_kabsch(Pj, q / w[None, :, None], w * w)
        new = np.matmul(Pj, np.swapaxes(Rj, 1, 2)) + tj[:, None, :]
        # A vertex influenced twice by j cannot happen: candidate slots are distinct joints.
        Y[v] += (w[None, :, None] * (new - old)).transpose(1, 0, 2)
        R[j], t[j] = Rj, tj
    return R, t


def smooth_skin(frames, vertex_part, adjacency, R, t, *, max_influences: int = 4, iterations: int = SKIN_ITERATIONS,
                candidates: int = SKIN_CANDIDATES, progress=None, tree=None,
                max_vertices: int = SKIN_FIT_VERTICES) -> Skin:
    """Smooth linear blend skin of a part skeleton, fitted to the animation (SSDR).

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference (bind) pose.
    vertex_part : (n,) int64
        Part of every vertex; ``-1`` (in no face) follows part 0 rigidly and is not fitted.
    adjacency : (K, K) bool
        Adjacent parts (:attr:`nearrigid.rig.skeleton.Skeleton.adjacency`).
    R : (K, T, 3, 3) float64
        Initial joint motions, e.g. :func:`nearrigid.fit_rigid_motions`.
    t : (K, T, 3) float64
    max_influences : int
        Joints per vertex, at most (glTF's ``JOINTS_0`` holds 4).
    iterations : int
        Alternations of the weight and the motion steps.
    candidates : int
        Joints a vertex's weights are solved over: its part and the adjacent parts nearest to it.
    progress : callable, optional
        ``progress(i, total)`` after every alternation (and the weight pass over all vertices
        when the motions are fitted on a sample).
    tree : nearrigid.rig.rotation_joints.JointTree, optional
        Rotation-only joints: ``R, t`` satisfy them (:func:`nearrigid.rig.rotation_joints.rotation_joints`)
        and the motion step keeps them (one :func:`~nearrigid.rig.rotation_joints.joint_sweep`
        of rotations and pivots instead of free per-joint Kabsch fits).
    max_vertices : int
        The alternations run on a fixed sample of this many vertices at most (stratified by
        part); every vertex's weights are then solved once against the fitted motions.

    Returns
    -------
    Skin
        ``(n, max_influences)`` joints and weights, and the re-fitted motions.

    Notes
    -----
    Smooth Skinning Decomposition with Rigid Bones (Le & Deng 2012) with the bones fixed to the
    parts: weights start one-hot on the vertex's part (the rigid skin), each weight step solves
    ``min_w sum_t ||sum_j w_j (R_j^t p + t_j^t) - x^t||^2`` with ``w >= 0``, ``sum w = 1`` over
    the vertex's part and the parts adjacent to it, keeping the ``max_influences`` largest, and
    each motion step re-fits every joint's rigid motions to those weights. Both steps never
    increase the error, so the result is at least as good as the rigid skin (with ``tree``: as
    the rigid skin of the same rotation-only joints). Above ``max_vertices`` the joint motions
    are fitted on the sample only (they have a few hundred unknowns per frame; the sample
    determines them) and the last weight step is every vertex's own exact solve against them,
    so a vertex outside the sample still never fits worse than its rigid skin.
    """
    X = _validate.as_frames(frames)
    vp = np.asarray(vertex_part, dtype=np.int64)
    T, n, _ = X.shape
    adjacency = np.asarray(adjacency, dtype=bool)
    K = len(adjacency)
    if vp.shape != (n,) or vp.max() >= K:
        raise _validate.InputError(f"vertex_part: expected ({n},) parts below {K}, got shape {vp.shape}")
    if int(max_influences) < 1 or int(iterations) < 0 or int(max_vertices) < 1:
        raise _validate.InputError("max_influences, max_vertices: expected >= 1 and iterations >= 0")
    R = np.array(R, dtype=np.float64)
    # Fitted in the unit frame of the reference pose: the Gram matrices square coordinates.
    frame = unit_frame(X[0])
    t = frame.translations_to_unit(R, np.asarray(t, dtype=np.float64))
    use = np.flatnonzero(vp >= 0)
    P = frame.to_unit(X[0, use])
    C, valid = _candidates(P, vp[use], adjacency, int(candidates))
    fit = _fit_sample(vp[use], int(max_vertices))
    utree = None if tree is None else _unit_tree(tree, frame)
    W = np.zeros(C.shape)
    W[:, 0] = 1.0
    P1 = np.concatenate([P, np.ones((len(P), 1))], axis=1)
    total = int(iterations) + (fit is not None)
    bar = (lambda i: progress(i, total)) if progress is not None else (lambda i: None)
    sub = slice(None) if fit is None else fit
    Xs = np.ascontiguousarray(frame.to_unit(X[:, use[sub]]).transpose(1, 0, 2))  # vertex-major (n, T, 3)
    Ws, R, t, utree = _alternate(Xs, P1[sub], C[sub], valid[sub], W[sub], R, t, utree, int(iterations),
                                 int(max_influences), bar)
    del Xs
    if fit is None:
        W = Ws
    else:  # the motions fitted on the sample; every vertex's weights solved once against them
        W[fit] = Ws
        W = _all_weights(X, frame, use, P1, C, valid, W, np.concatenate([R, t[..., None]], axis=-1),
                         int(max_influences))
        bar(total)
    J = min(int(max_influences), C.shape[1])
    top = np.argsort(-W, axis=1, kind="stable")[:, :J]
    joints = np.zeros((n, J), dtype=np.int64)
    weights = np.zeros((n, J))
    joints[use] = np.take_along_axis(C, top, axis=1)
    weights[use] = np.take_along_axis(W, top, axis=1)
    joints[use] = np.where(weights[use] > 0, joints[use], 0)
    weights[vp < 0, 0] = 1.0
    out_tree = None if utree is None else type(tree)(tree.parents, frame.from_unit(utree.pivots), tree.centres)
    return Skin(joints=joints, weights=weights, R=R, t=frame.translations_from_unit(R, t), tree=out_tree)


def _fit_sample(vp: np.ndarray, limit: int):
    """Sorted indices of at most ``limit`` vertices the motions are fitted on, or None for all.

    A fixed random sample, stratified by part so that a small part keeps its share (at least
    ``min(its size, SKIN_SAMPLE_PART_MIN)`` vertices).
    """
    n = len(vp)
    if n <= limit:
        return None
    rng = np.random.default_rng(0)
    key = rng.random(n)
    order = np.lexsort((key, vp))  # by part, random within a part
    counts = np.bincount(vp, minlength=int(vp.max()) + 1)
    keep = np.minimum(counts, np.maximum(np.round(counts * (limit / n)).astype(np.int64), SKIN_SAMPLE_PART_MIN))
    rank = np.arange(n) - np.repeat(np.cumsum(counts) - counts, counts)
    return np.sort(order[rank < np.repeat(keep, counts)])


def _alternate(X, P1, C, valid, W, R, t, utree, iterations, max_influences, bar):
    """SSDR alternations of the weight and the motion steps on vertex-major ``X (n, T, 3)``."""
    P = P1[:, :3]
    for it in range(iterations):
        M = np.concatenate([R, t[..., None]], axis=-1)  # (K, T, 3, 4)
        W = _weight_step(X, P1, C, valid, W, M, max_influences)
        if utree is None:
            Y = _skinned_frames(P1, C, W, M)
            R, t = _bone_step(X, P, C, W, R, t, Y)
        else:
            R, t, utree, Y = joint_sweep(X, P, C, W, R, t, utree)
        bar(it + 1)
        if log.isEnabledFor(logging.DEBUG):
            log.debug("smooth skin iteration %d: %.4g RMS (unit frame)", it, float(np.sqrt(((Y - X) ** 2).mean())))
    return W, R, t, utree


def _all_weights(X, frame, use, P1, C, valid, W, M, max_influences):
    """The weight step of every vertex ``use`` against the motions ``M``, a block of frames at a time.

    Reads ``X (T, n, 3)`` (world frame) block by block: no ``(n, T, 3)`` copy of the animation.
    """
    T = X.shape[0]
    block = max(1024, SKIN_CHUNK_BYTES // (8 * 3 * T))
    out = W.copy()
    for lo in range(0, len(use), block):  # vertex blocks bound the unit-frame copies
        sl = slice(lo, lo + block)
        Xb = np.ascontiguousarray(frame.to_unit(X[:, use[sl]]).transpose(1, 0, 2))
        out[sl] = _weight_step(Xb, P1[sl], C[sl], valid[sl], W[sl], M, max_influences)
    return out


def _unit_tree(tree, frame):
    return type(tree)(tree.parents, frame.to_unit(tree.pivots), frame.to_unit(tree.centres))
