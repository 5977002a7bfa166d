"""Rotation-only joints: a joint tree whose non-root joints only turn about fixed pivots.

The root joint moves freely (rotation and translation); every other joint ``k`` turns about its
pivot ``c_k`` (rest coordinates, fixed relative to its parent), so its world motion is its
parent's composed with a rotation ``Q_k`` about ``c_k``::

    R_k = R_p Q_k,    t_k = R_p c_k + t_p - R_k c_k.

Pivots and rotations are fitted together to the animation by block coordinate descent on one
least-squares objective: each step minimises it exactly over one joint's rotations (its whole
subtree turned about its world pivot, a Kabsch fit about a fixed centre per frame) or one
joint's pivot (linear: the subtree shifts by ``(R_p - R_k) dc``), so the error never rises.
The same steps, with linear-blend weights, are the smooth skin's bone step
(:func:`nearrigid.rig.skinning.smooth_skin` with ``tree=``).
"""

from __future__ import annotations

import logging
import numpy as np
import scipy.sparse as sp

from .. import validate as _validate
from ..constants import RIG_FIT_VERTICES, RIG_NEWTON_STEPS, RIG_PIVOT_PULL, RIG_SWEEPS, RIG_TOLERANCE
from ..rotations import closest_rotation
from ..unit_frame import unit_frame
from .joint_tree import JointTree, compose_motions, tree_order  # noqa: F401  (the fit's tree and composition)

log = logging.getLogger(__name__)


def joint_pivots(parents, R, t, centres, pull: float = RIG_PIVOT_PULL) -> np.ndarray:
    """Le & Deng's (2014) joint positions: the point each part and its parent move alike.

    Parameters
    ----------
    parents : (K,) int64
    R : (K, T, 3, 3) float64
        Free rigid motions of the parts, ``x_t = R x_0 + t``.
    t : (K, T, 3) float64
    centres : (K, 3) float64
        Boundary centres the pivots are pulled toward (a hinge leaves a line of solutions).
    pull : float
        Weight of that pull per frame, against ``||R_p - R_k||^2``.

    Returns
    -------
    (K, 3) float64
        The root keeps its centre.

    Notes
    -----
    ``min_c sum_t ||(R_p^t - R_k^t) c - (t_k^t - t_p^t)||^2 + pull T ||c - b_k||^2``.
    """
    parents = np.asarray(parents, dtype=np.int64)
    out = np.array(centres, dtype=np.float64)
    k = np.flatnonzero(parents >= 0)
    B = R[parents[k]] - R[k]  # (k, T, 3, 3)
    T = R.shape[1]
    A = np.einsum("ktab,ktac->kbc", B, B) + pull * T * np.eye(3)
    rhs = np.einsum("ktab,kta->kb", B, t[k] - t[parents[k]]) + pull * T * out[k]
    out[k] = np.linalg.solve(A, rhs[..., None])[..., 0]
    return out


def constrain(tree: JointTree, R, t) -> tuple[np.ndarray, np.ndarray]:
    """The free world motions' local rotations (``R_p^T R_k``) about the pivots, composed."""
    parents = tree.parents
    Q = np.array(R, dtype=np.float64)
    k = np.flatnonzero(parents >= 0)
    Q[k] = np.swapaxes(R[parents[k]], -1, -2) @ R[k]
    root = int(np.flatnonzero(parents < 0)[0])
    return compose_motions(tree, R[root], t[root], Q)


# ------------------------------------------------------------------------------ the sweep


class _State:
    """Vertex-major targets ``X (n, T, 3)``, skin ``Z (n, 4K)`` and current prediction ``Y``."""

    def __init__(self, X, P, C, W, R, t):
        n, c = C.shape
        K = R.shape[0]
        P1 = np.concatenate([P, np.ones((n, 1))], axis=1)
        rows = np.repeat(np.arange(n), 4 * c)
        cols = (4 * C[:, :, None] + np.arange(4)).ravel()
        vals = (W[:, :, None] * P1[:, None, :]).ravel()
        keep = vals != 0
        self.Z = sp.csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(n, 4 * K))
        self.X, self.C, self.W = X, C, W
        self.R, self.t = R.copy(), t.copy()
        self.Y = self.predict(np.arange(n), np.ones(K, dtype=bool))

    def predict(self, rows, joints) -> np.ndarray:
        """``(len(rows), T, 3)``: the skin of ``rows`` counting only the ``joints`` mask."""
        K, T = self.R.shape[:2]
        M = np.concatenate([self.R, self.t[..., None]], axis=-1) * joints[:, None, None, None]
        Mmat = M.transpose(0, 3, 1, 2).reshape(4 * K, 3 * T)
        Zr = self.Z if isinstance(rows, slice) else self.Z[rows]
        return (Zr @ Mmat).reshape(Zr.shape[0], T, 3)

    def share(self, sub):
        """Rows with weight on the joints ``sub`` (``slice(None)`` for all) and that weight ``s (rows,)``."""
        s = (self.W * sub[self.C]).sum(axis=1)
        rows = np.flatnonzero(s > 0)
        if rows.size == s.size:  # every row (the root's subtree): views instead of gathers
            return slice(None), s
        return rows, s[rows]


def _cross(B, A) -> np.ndarray:
    """``(T, 3, 3)``: ``sum_v B_v A_v^T`` per frame of vertex-major ``(n, T, 3)`` arrays (BLAS)."""
    return np.matmul(B.transpose(1, 2, 0), A.transpose(1, 0, 2))


def _turn(state: _State, j: int, sub, parent: int, pivot):
    """Best rotation of subtree ``j`` about its world pivot, every frame (root: rotation + shift)."""
    rows, s = state.share(sub)
    if s.size < 2:
        return
    a = state.predict(rows, sub)
    r = state.X[rows] - state.Y[rows]
    if parent < 0:
        centre = a.mean(axis=0)  # (T, 3)
        A = a - centre
        target = r + a
        shift_to = target.mean(axis=0)
        D = closest_rotation(_cross(target - shift_to, A))
        tau = shift_to - np.einsum("tab,tb->ta", D, centre)
    else:
        p = np.einsum("tab,b->ta", state.R[j], pivot) + state.t[j]
        A = a - s[:, None, None] * p
        D = closest_rotation(_cross(r + A, A))
        tau = p - np.einsum("tab,tb->ta", D, p)
    new = np.matmul(a.transpose(1, 0, 2), np.swapaxes(D, 1, 2)).transpose(1, 0, 2) + s[:, None, None] * tau
    state.Y[rows] += new - a
    idx = np.flatnonzero(sub)
    state.R[idx] = D @ state.R[idx]
    state.t[idx] = np.einsum("tab,ktb->kta", D, state.t[idx]) + tau


def _slide(state: _State, tree: JointTree, j: int, sub, pivots, pull: float):
    """Best pivot of joint ``j`` (rest coordinates): its subtree shifts by ``(R_p - R_j) dc``."""
    rows, s = state.share(sub)
    if s.size == 0:
        return
    T = state.R.shape[1]
    B = state.R[tree.parents[j]] - state.R[j]  # (T, 3, 3)
    g = (s @ (state.X[rows] - state.Y[rows]).reshape(s.size, -1)).reshape(T, 3)
    s2 = float(s @ s)
    lam = pull * s2 * T
    A = s2 * np.einsum("tab,tac->bc", B, B) + lam * np.eye(3)
    dc = np.linalg.solve(A, np.einsum("tab,ta->b", B, g) + lam * (tree.centres[j] - pivots[j]))
    u = B @ dc  # (T, 3)
    pivots[j] += dc
    state.Y[rows] += s[:, None, None] * u
    state.t[np.flatnonzero(sub)] += u


def joint_sweep(X, P, C, W, R, t, tree: JointTree, *, sweeps: int = 1, pivots: bool = True,
                pull: float = RIG_PIVOT_PULL, tolerance: float = 0.0, newton: int = RIG_NEWTON_STEPS):
    """Block coordinate descent of the joints' rotations (top-down), then pivots, ``sweeps`` times.

    Parameters
    ----------
    X : (n, T, 3) float64
        Targets, vertex-major, in the frame ``R, t`` and the pivots use.
    P : (n, 3) float64
        Rest positions.
    C, W : (n, c)
        Influencing joints and weights of every vertex (rows summing to 1).
    R, t : (K, T, 3, 3), (K, T, 3)
        World motions satisfying ``tree``'s constraint.
    tree : JointTree
    sweeps, pivots, pull, tolerance
        Stop early when a sweep lowers the squared error by less than ``tolerance`` of it.
    newton : int
        Levenberg-Marquardt steps of all rotations at once (:func:`nearrigid.rig.joint_newton.joint_newton`)
        that start every sweep.

    Returns
    -------
    R, t, tree, Y
        Constrained motions, the tree with its new pivots, the skinned frames ``(n, T, 3)``.
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):  # small products: threads only contend (10x slower under load)
        return _sweeps(X, P, C, W, R, t, tree, sweeps, pivots, pull, tolerance, newton)


def _sweeps(X, P, C, W, R, t, tree, sweeps, pivots, pull, tolerance, newton):
    from .joint_newton import joint_newton

    state = _State(X, P, C, W, R, t)
    sub = tree.subtrees()
    piv = np.array(tree.pivots, dtype=np.float64)
    before = float(((state.Y - X) ** 2).sum())
    for it in range(int(sweeps)):
        if newton:
            cur = JointTree(tree.parents, piv, tree.centres)
            state = _State(X, P, C, W, *joint_newton(X, P, C, W, state.R, state.t, cur, sub, iterations=newton))
        for j in tree.order:  # joints (tens), each vectorised over its vertices and frames
            _turn(state, j, sub[j], int(tree.parents[j]), piv[j])
        if pivots:
            cur = JointTree(tree.parents, piv, tree.centres)
            for j in tree.order[1:]:
                _slide(state, cur, j, sub[j], piv, pull)
        after = float(((state.Y - X) ** 2).sum())
        log.debug("joint sweep %d: squared error %.6g", it, after)
        if before - after <= tolerance * before:
            break
        before = after
    return state.R, state.t, JointTree(tree.parents, piv, tree.centres), state.Y


def rotation_joints(frames, vertex_part, parents, R, t, centres, *, sweeps: int = RIG_SWEEPS,
                    max_vertices: int = RIG_FIT_VERTICES):
    """Rotation-only joint motions and pivots fitted to a part animation.

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose.
    vertex_part : (n,) int64
        Part (joint) of every vertex; ``-1`` is not fitted.
    parents : (K,) int64
        The joint tree, one root.
    R : (K, T, 3, 3) float64
        Free rigid motions of the parts (:func:`nearrigid.fit_rigid_motions`).
    t : (K, T, 3) float64
    centres : (K, 3) float64
        Centre of each part's boundary with its parent (the root's: any point of it).
    sweeps : int
        Coordinate-descent sweeps at most.
    max_vertices : int
        Fit on a fixed sample of this many vertices at most.

    Returns
    -------
    R, t : (K, T, 3, 3), (K, T, 3)
        World motions: the root free, every other joint a rotation about its pivot.
    tree : JointTree

    Notes
    -----
    Pivots start at :func:`joint_pivots`, rotations at the free ones (``Q_k = R_p^T R_k``); then
    :func:`joint_sweep` minimises ``sum_{t,v} ||R_k p_v + t_k - x_v||^2 + pull T n_k ||c_k - b_k||^2``.
    """
    X = _validate.as_frames(frames)
    vp = np.asarray(vertex_part, dtype=np.int64)
    parents = np.asarray(parents, dtype=np.int64)
    frame = unit_frame(X[0])
    Ru = np.asarray(R, dtype=np.float64)
    tu = frame.translations_to_unit(Ru, np.asarray(t, dtype=np.float64))
    bu = frame.to_unit(np.asarray(centres, dtype=np.float64))
    tree = JointTree(parents, joint_pivots(parents, Ru, tu, bu), bu)
    Ru, tu = constrain(tree, Ru, tu)
    use = np.flatnonzero(vp >= 0)
    if use.size > max_vertices:
        use = np.sort(np.random.default_rng(0).choice(use, int(max_vertices), replace=False))
    Xv = np.ascontiguousarray(frame.to_unit(X[:, use]).transpose(1, 0, 2))
    C = vp[use][:, None]
    Ru, tu, tree, _ = joint_sweep(Xv, Xv[:, 0], C, np.ones(C.shape), Ru, tu, tree, sweeps=sweeps,
                                  tolerance=RIG_TOLERANCE)
    pivots = tree.pivots * frame.scale + frame.center
    out = JointTree(parents, pivots, np.asarray(centres, dtype=np.float64))
    return Ru, frame.translations_from_unit(Ru, tu), out
