"""``joint_newton()``: all rotation-only joints of a frame turned at once (Levenberg-Marquardt).

Coordinate descent over single joints (:func:`nearrigid.rig.rotation_joints.joint_sweep`) is
slow where a parent and a child trade rotations; a Gauss-Newton step over every joint's rotation
(and the root's translation) per frame takes the coupling into account.
"""

from __future__ import annotations

import numpy as np

from ..constants import RIG_NEWTON_DAMPING, RIG_NEWTON_VERTICES


def _hat(v: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` cross-product matrices of ``v (..., 3)``."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out


def _exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues: ``(..., 3, 3)`` rotations of rotation vectors ``w (..., 3)``."""
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = _hat(w)
    small = theta < 1e-12
    s = np.where(small, 1.0, np.sin(theta) / np.where(small, 1.0, theta))
    c = np.where(small, 0.5, (1.0 - np.cos(theta)) / np.where(small, 1.0, theta) ** 2)
    return np.eye(3) + s * K + c * (K @ K)


def _carried(P, Wd, R, t, subT):
    """``(n, K, 3)``: ``sum_{i in sub(a)} w_vi (R_i p_v + t_i)``, what joint ``a`` carries of ``v``."""
    n, K = Wd.shape
    Yi = Wd[:, :, None] * ((P @ R.transpose(2, 0, 1).reshape(3, 3 * K)).reshape(n, K, 3) + t)
    return (Yi.transpose(0, 2, 1).reshape(n * 3, K) @ subT).reshape(n, 3, K).transpose(0, 2, 1)


def _normal_equations(D, r, sub_root):
    """``N, g`` of the step: rotation ``w_a`` moves ``y_v`` by ``w_a x D_va``; ``tau`` by ``tau``."""
    n, K, _ = D.shape
    flat = D.reshape(n, 3 * K)
    G4 = (flat.T @ flat).reshape(K, 3, K, 3)
    tr = np.einsum("aibi->ab", G4)
    N = np.zeros((3 * K + 3, 3 * K + 3))
    N[:3 * K, :3 * K] = (tr[:, None, :, None] * np.eye(3)[None, :, None, :] - G4.transpose(2, 1, 0, 3)).reshape(3 * K, 3 * K)
    cross = _hat(D.sum(axis=0))  # (K, 3, 3): sum_v [d_va]_x
    N[:3 * K, 3 * K:] = cross.reshape(3 * K, 3)
    N[3 * K:, :3 * K] = N[:3 * K, 3 * K:].T
    N[3 * K:, 3 * K:] = n * np.eye(3) if sub_root else 0.0
    g = np.concatenate([np.cross(D, r[:, None, :]).sum(axis=0).ravel(), r.sum(axis=0)])
    return N, g


def _apply(tree, R, t, w, tau, root):
    """Motions of one frame after turning every joint ``a`` by ``Exp(w_a)`` about its world pivot."""
    from .joint_tree import compose_motions

    parents = tree.parents
    Q = R.copy()
    k = np.flatnonzero(parents >= 0)
    Rp = R[parents[k]]
    Q[k] = np.swapaxes(Rp, -1, -2) @ _exp(w[k]) @ R[k]  # R_p^T Exp(w) R_p Q_k
    E = _exp(w[root])
    p = R[root] @ tree.pivots[root] + t[root]
    R_root = E @ R[root]
    t_root = E @ (t[root] - p) + p + tau
    Rn, tn = compose_motions(tree, R_root[None], t_root[None], Q[:, None])
    return Rn[:, 0], tn[:, 0]


def joint_newton(X, P, C, W, R, t, tree, sub, *, iterations: int = 1, max_vertices: int = RIG_NEWTON_VERTICES):
    """Levenberg-Marquardt steps of every frame's joint rotations, pivots fixed.

    Parameters
    ----------
    X : (n, T, 3) float64
        Targets, vertex-major.
    P : (n, 3) float64
    C, W : (n, c)
        Skin joints and weights (rows summing to 1).
    R, t : (K, T, 3, 3), (K, T, 3)
        World motions satisfying ``tree``.
    tree : nearrigid.rig.rotation_joints.JointTree
    sub : (K, K) bool
        :meth:`JointTree.subtrees`.
    iterations : int
    max_vertices : int
        The step is solved on a fixed sample of this many vertices at most; it is kept only if
        it lowers the frame's error over all of them.

    Returns
    -------
    R, t
        A frame keeps its motions when no damped step lowers its error.

    Notes
    -----
    With ``D_va = sum_{i in sub(a)} w_vi y_vi - s_va p_a`` (the part of vertex ``v`` that joint
    ``a`` carries, about its world pivot ``p_a``), ``dy_v = sum_a w_a x D_va + tau``: the normal
    equations come from one ``(3K, 3K)`` Gram matrix of ``D`` per frame.
    """
    import scipy.sparse as sp

    K, T = R.shape[:2]
    n = len(P)
    R, t = R.copy(), t.copy()
    root = int(np.flatnonzero(tree.parents < 0)[0])
    rows = np.repeat(np.arange(n), C.shape[1])
    Wfull = sp.csr_matrix((W.ravel(), (rows, C.ravel())), shape=(n, K))
    pick = np.arange(n) if n <= max_vertices else np.sort(np.random.default_rng(0).choice(n, int(max_vertices), replace=False))
    Wd = Wfull[pick].toarray()
    subT = sub.T.astype(np.float64)
    S = Wd @ subT  # (n, K): weight each joint's subtree carries
    P1 = np.concatenate([P, np.ones((n, 1))], axis=1)
    Z = _skin_matrix(P1, Wfull)

    Xf = np.ascontiguousarray(X.transpose(1, 0, 2))  # frame-major: one frame is contiguous

    def error(Rf, tf, f):
        M = np.concatenate([Rf, tf[..., None]], axis=-1).transpose(0, 2, 1).reshape(4 * K, 3)
        d = (Z @ M - Xf[f]).ravel()
        return float(d @ d)

    for f in range(T):  # frames, each vectorised over vertices and joints
        Rf, tf = R[:, f], t[:, f]
        for _ in range(int(iterations)):
            A = _carried(P[pick], Wd, Rf, tf, subT)
            p = np.einsum("kab,kb->ka", Rf, tree.pivots) + tf
            N, g = _normal_equations(A - S[:, :, None] * p, X[pick, f] - A[:, root], True)
            before = error(Rf, tf, f)
            scale = np.trace(N) / len(N) + np.finfo(float).tiny
            for mu in RIG_NEWTON_DAMPING:  # damping tried in turn until the step helps
                step = np.linalg.solve(N + mu * np.diag(np.diag(N)) + 1e-9 * scale * np.eye(len(N)), g)
                Rn, tn = _apply(tree, Rf, tf, step[:3 * K].reshape(K, 3), step[3 * K:], root)
                if error(Rn, tn, f) < before:
                    Rf, tf = Rn, tn
                    break
            else:
                break
        R[:, f], t[:, f] = Rf, tf
    return R, t


def _skin_matrix(P1, Wfull):
    """``(n, 4K)`` CSR: row ``v`` holds ``w_vi p~_v`` in joint ``i``'s four columns."""
    import scipy.sparse as sp

    coo = Wfull.tocoo()
    n, K = Wfull.shape
    vals = (coo.data[:, None] * P1[coo.row]).ravel()
    cols = (4 * coo.col[:, None] + np.arange(4)).ravel()
    return sp.csr_matrix((vals, (np.repeat(coo.row, 4), cols)), shape=(n, 4 * K))
