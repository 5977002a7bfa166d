"""Global rigid-fit refinement of a segmentation: rigid fits and α-expansion on one energy.

Beyond the paper (whose Sec. 3.2 greedy search decides where cuts land across continuous bends and
never asks whether the parts move rigidly): minimise

``E(L) = sum_f a_f r_f(L_f) + lambda sum_(i,j) l_ij c_ij [L_i != L_j]``

by alternating area-weighted Kabsch fits per part and frame with α-expansion moves, every part
kept one connected patch.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .. import validate as _validate
from ..paper.boundary import deformation_weight
from ..paper.clustering import merge_islands
from ..constants import REFINE_ALPHA, REFINE_LAMBDA, REFINE_MAX_ITERATIONS, REFINE_MAX_SWEEPS, REFINE_REACH, REFINE_RTOL
from ..paper.dual_graph import DualGraph, dual_graph, graph_components, robust_mean
from ..rigidity import bbox_diagonal, fit_weighted_rigid_motions
from ..rotations import closest_rotation

log = logging.getLogger(__name__)

#: Values per block of frames in the expanded-square product and the fits (8 bytes each).
_BLOCK_VALUES = 4_000_000
#: Largest per-face moment table :class:`RigidEnergy` keeps (8 bytes each; a 3000-face coarse mesh of 50 frames needs 2M).
_MOMENT_VALUES = 6_000_000
#: Largest table of band vertex positions :func:`refine` builds (8 bytes each; the band of the
#: 1.08M-face horse, 49 frames, needs about 33M); above it the fits and costs take the direct paths.
_ACTIVE_VALUES = 100_000_000


@dataclass(frozen=True)
class Refinement:
    """Result of :func:`refine`.

    Attributes
    ----------
    labels : (m,) int64
        Part of every face, ``0..K-1`` (the input's parts renumbered in order of first appearance),
        each part one connected patch.
    energy : (s,) float64
        ``E`` after every rigid fit: the input labels first, then after each round of expansions.
    R : (K, T, 3, 3) float64
    t : (K, T, 3) float64
        Area-weighted best rigid motion of every part for ``labels``.
    moves : int
        Accepted expansion moves.
    """

    labels: np.ndarray
    energy: np.ndarray
    R: np.ndarray
    t: np.ndarray
    moves: int

    @property
    def n_parts(self) -> int:
        return int(self.labels.max()) + 1


def _principal_diagonal(V) -> float:
    """Diagonal of the bounding box of ``V (n, 3)`` in its principal axes (rotation invariant)."""
    P = V - V.mean(axis=0)
    axes = np.linalg.eigh(P.T @ P)[1]
    Q = P @ axes
    return bbox_diagonal(Q)


def _times_p(S, P) -> sp.csr_matrix:
    """``W (3K, n)`` with ``W[3k + a, v] = S[k, v] P[v, a]``: ``W @ Q`` is ``sum_v S_kv p q^T`` per part, no ``(n, 9)`` temporary."""
    C = sp.coo_matrix(S)
    return sp.csr_matrix(((C.data[:, None] * P[C.col]).ravel(), ((3 * C.row[:, None] + np.arange(3)).ravel(), np.repeat(C.col, 3))),
                         shape=(3 * S.shape[0], S.shape[1]))


def _one_hot(rows, cols, shape) -> sp.csc_matrix:
    """``shape`` matrix with a 1 at ``(rows[c], cols[c])``, ``cols`` strictly increasing: the part indicator of a labelling.

    Built as CSC, one entry per listed column, without the COO conversion of ``(data, (rows, cols))``.
    Its product with a dense ``X`` reads ``X``'s rows in order and adds them to their row of the
    result in increasing column order, the order of the canonical CSR product: the same sums, bit
    for bit (every weight is 1), at less cost on the moment tables (a few part rows stay in cache).
    """
    cols = np.asarray(cols)
    index = np.int32 if max(shape) < np.iinfo(np.int32).max else np.int64  # scipy's own choice, without its checks
    indptr = np.zeros(shape[1] + 1, dtype=index)
    indptr[cols + 1] = 1
    np.cumsum(indptr, out=indptr)
    return sp.csc_matrix((np.ones(len(cols)), np.asarray(rows, dtype=index), indptr), shape=shape)


class RigidEnergy:
    """The energy's fixed ingredients on one mesh: areas, scales, boundary weights, fits and costs.

    Parameters
    ----------
    frames : (T, n, 3) float64
    faces : (m, 3) int64
    graph : DualGraph
    D : (E,) float64
        Eq. 4 deformation distance per dual edge (``c_ij`` falls where it is large).
    lam : float
        Weight of the boundary term (dimensionless, see Notes).
    alpha : float
        Weight of the deformation factor in ``c_ij = (1 - alpha) + alpha avg(D) / (avg(D) + D_ij)``.

    Notes
    -----
    Both terms are normalised to be dimensionless and independent of the tessellation: the data
    term is ``sum_f (a_f / A) r_f(L_f) (1000 / d)^2 / 3`` (``A`` the total area, ``d`` the
    diagonal of the reference pose's bounding box along its principal axes, so that a rigid
    motion of the input changes nothing: an area integral of the squared residual in per-mille of the diagonal,
    about the square of the Kavan rigidity error) and the boundary term
    ``lambda sum l_ij c_ij / sqrt(A)`` (a length integral). ``D_ij / avg(D)`` is a ratio and so
    also keeps its meaning under refinement. In the issue's form ``E = sum a_f r_f + lambda' sum
    l c [.]`` this is ``lambda' = 3 lambda sqrt(A) (d / 1000)^2``.
    """

    def __init__(self, frames, faces, graph: DualGraph, D, lam: float = REFINE_LAMBDA, alpha: float = REFINE_ALPHA):
        self.X = frames
        self.F = faces
        self.graph = graph
        self.T = frames.shape[0]
        self.area = graph.face_area
        A = max(float(self.area.sum()), np.finfo(np.float64).tiny)
        d = _principal_diagonal(frames[0])
        self.scale = (1000.0 / d) ** 2 / 3.0
        self.total_area = A
        self.lam = float(lam)
        D = np.asarray(D, dtype=np.float64)
        c = (1.0 - alpha) + alpha * deformation_weight(D, robust_mean(D))
        self.pair_weight = self.lam * graph.edge_length / np.sqrt(A) * c
        self.centre = frames.mean(axis=1)  # (T, 3): each frame centred, which leaves residuals unchanged
        self._p_mean = frames[0].mean(axis=0)

    def fit(self, labels, n_parts: int, residuals: bool = False):
        """Area-weighted Kabsch per part and frame: vertex ``v`` weighs ``sum a_f / 3`` over its faces in the part."""
        if self.face_moments is not None:
            out = self.fit_moments(self.part_moments(np.arange(len(labels)), labels, n_parts))
            return out if residuals else out[:2]
        F = self.F
        return fit_weighted_rigid_motions(self.X, np.repeat(labels, 3), F.ravel(), np.repeat(self.area / 3.0, 3), n_parts, residuals=residuals)

    @property
    def face_moments(self):
        """``(m, 5 + 13 T)`` weighted moments of every face's corners (:meth:`fit_moments` layout), or None on large meshes.

        The split/merge search fits dozens of labellings, candidate splits and every adjacent
        union of the same mesh: summing these rows per part replaces rebuilding the sparse
        vertex products of :func:`fit_weighted_rigid_motions` each time (moments add, so a
        union's are the sum of its parts'). Above ``_MOMENT_VALUES`` the table would cost more
        memory than the fits save, and :meth:`fit` keeps the direct path.
        """
        if not hasattr(self, "_face_moments"):
            m, n = len(self.F), self.X.shape[1]
            self._face_moments = None
            if m * (5 + 13 * self.T) <= _MOMENT_VALUES:
                V = self.vertex_rows(np.arange(n))
                self._face_moments = np.asarray(self.corners(np.arange(m), n) @ V)
                self.vertex_moments = V  # unit weights: the per-vertex (Kavan) fits of the rigidity error
        return self._face_moments

    def corners(self, faces_idx, n_vertices: int, vertex_index=None) -> sp.csr_matrix:
        """``(len(faces_idx), n_vertices)``: weight ``a_f / 3`` on each listed face's corners.

        ``vertex_index`` (``(n,)``, optional) renumbers the mesh's vertices to columns.
        """
        tri = self.F[faces_idx].ravel()
        cols = tri if vertex_index is None else vertex_index[tri]
        rows = np.repeat(np.arange(len(faces_idx)), 3)
        return sp.csr_matrix((np.repeat(self.area[faces_idx] / 3.0, 3), (rows, cols)), shape=(len(faces_idx), n_vertices))

    def centred(self, vertices):
        """``P (v, 3)``, ``Q (v, T, 3)``: the vertices' reference and frame positions, each frame centred (see :meth:`fit_moments`)."""
        return self.X[0, vertices] - self._p_mean, np.swapaxes(self.X[:, vertices] - self.centre[:, None, :], 0, 1)

    def vertex_rows(self, vertices) -> np.ndarray:
        """``(len(vertices), 5 + 13 T)``: moments of single vertices of unit weight (:meth:`fit_moments` layout)."""
        T = self.T
        vertices = np.asarray(vertices)
        nv = len(vertices)
        out = np.empty((nv, 5 + 13 * T))
        # Whole rows in blocks of vertices: each block's writes are contiguous in the table.
        block = max(1, _BLOCK_VALUES // (13 * T))
        for v0 in range(0, nv, block):
            v = vertices[v0:v0 + block]
            rows = out[v0:v0 + block]
            P, Q = self.centred(v)
            rows[:, 0] = 1.0
            rows[:, 1:4] = P
            rows[:, 4] = np.einsum("va,va->v", P, P)
            rows[:, 5:5 + 3 * T].reshape(len(v), T, 3)[...] = Q
            rows[:, 5 + 3 * T:5 + 4 * T] = np.einsum("vta,vta->vt", Q, Q)
            np.multiply(P[:, None, :, None], Q[:, :, None, :], out=rows[:, 5 + 4 * T:].reshape(len(v), T, 3, 3))
        return out

    def summed_moments(self, S, vertices=None) -> np.ndarray:
        """``S @ vertex_rows(vertices)`` for a sparse ``S (K, len(vertices))`` of vertex weights, without those rows.

        One pass over the frames: what the fits of a large mesh's fixed faces need. ``vertices``
        (default: all, ``S (K, n)``) restricts the pass to a few of them, so a change of a few
        vertices' parts costs in proportion to those vertices, and weights may be negative.
        """
        S = sp.csr_matrix(S)
        S.sum_duplicates()
        T = self.T
        X = self.X if vertices is None else self.X[:, np.asarray(vertices)]
        K, n = S.shape
        P = X[0] - self._p_mean
        M = np.empty((K, 5 + 13 * T))
        M[:, 0] = np.asarray(S.sum(axis=1)).ravel()
        M[:, 1:4] = S @ P
        M[:, 4] = S @ np.einsum("va,va->v", P, P)
        W = _times_p(S, P)
        Q = np.empty((n, 3))
        for t in range(T):
            np.subtract(X[t], self.centre[t], out=Q)
            M[:, 5 + 3 * t:8 + 3 * t] = S @ Q
            M[:, 5 + 3 * T + t] = S @ np.einsum("va,va->v", Q, Q)
            M[:, 5 + 4 * T + 9 * t:14 + 4 * T + 9 * t] = (W @ Q).reshape(K, 9)
        return M

    def part_moments(self, faces_idx, part, n_parts: int) -> np.ndarray:
        """``(n_parts, 5 + 13 T)``: :attr:`face_moments` of ``faces_idx`` (increasing) summed by ``part`` (needs the table)."""
        return np.asarray(_one_hot(part, faces_idx, (n_parts, len(self.F))) @ self.face_moments)

    def fit_moments(self, M):
        """``(R, t, sq)`` of :func:`fit_weighted_rigid_motions` from summed moments ``M (K, 5 + 13 T)``.

        Columns: weight, ``sum w p`` (3), ``sum w |p|^2``, ``sum w q_t`` (3 T), ``sum w |q_t|^2`` (T),
        ``sum w p q_t^T`` (9 T, ``[t, a, b] = p_a q_b``), with ``p``, ``q_t`` the frame-centred
        positions, so the same formulas (and centring) as the direct fit.
        """
        T, K = self.T, M.shape[0]
        total = M[:, 0]
        count = np.maximum(total, np.finfo(np.float64).tiny)
        cP = M[:, 1:4] / count[:, None]
        cQ = M[:, 5:5 + 3 * T].reshape(K, T, 3) / count[:, None, None]
        H = M[:, 5 + 4 * T:].reshape(K, T, 3, 3) - total[:, None, None, None] * cP[:, None, :, None] * cQ[:, :, None, :]
        R = closest_rotation(np.swapaxes(H, 2, 3))
        trans = cQ + self.centre[None] - np.einsum("ktab,kb->kta", R, cP + self._p_mean)
        sxx = M[:, 4] - total * np.einsum("ka,ka->k", cP, cP)
        syy = M[:, 5 + 3 * T:5 + 4 * T] - total[:, None] * np.einsum("kta,kta->kt", cQ, cQ)
        sq = (T * sxx + syy.sum(axis=1)) - 2.0 * np.einsum("ktab,ktba->k", R, H)
        return R, trans, np.maximum(sq, 0.0)

    def _residual_coefficients(self, R, t) -> np.ndarray:
        """``(5 + 13 T, K)``: moments (:meth:`fit_moments` layout) times these are ``sum_t ||R_k p + tau_k - q_t||^2``."""
        K, T = R.shape[0], self.T
        c = self.centre
        tau = t - c[None, :, :] + np.einsum("ktab,b->kta", R, c[0])  # translation in centred coordinates
        C = np.empty((5 + 13 * T, K))
        C[0] = np.einsum("kta,kta->k", tau, tau)
        C[1:4] = 2.0 * np.einsum("ktba,ktb->ak", R, tau)
        C[4] = T
        C[5:5 + 3 * T] = -2.0 * tau.reshape(K, -1).T
        C[5 + 3 * T:5 + 4 * T] = 1.0
        C[5 + 4 * T:] = -2.0 * np.swapaxes(R, 2, 3).reshape(K, -1).T  # p_a q_b pairs with R[b, a]
        return C

    def data_total(self, sq) -> float:
        """Data term from the fits' summed squared residuals (:meth:`fit` with ``residuals``)."""
        return float(np.sum(sq)) * self.scale / (self.total_area * self.T)

    def vertex_residuals(self, vertices, R, t) -> np.ndarray:
        """``(len(vertices), K)`` mean over frames of ``||R_k x^0 + t_k - x^t||^2``.

        Notes
        -----
        The square is expanded so that nothing of size ``(n, K, T)`` is built:
        ``|p|^2 + |q|^2 + |tau|^2 + 2 tau.R p - 2 q.R p - 2 tau.q`` with frame-centred ``p, q``;
        the ``q.R p + tau.q`` terms of all frames are one product of the per-vertex ``(q p^T, q)``
        rows with the parts' ``(vec R, tau)`` columns.
        """
        X, c = self.X, self.centre
        K, T = R.shape[0], self.T
        nv = len(vertices)
        P = X[0, vertices] - c[0]
        # Translation in centred coordinates: q = R p + tau.
        tau = t - c[None, :, :] + np.einsum("ktab,b->kta", R, c[0])
        e = np.einsum("va,va->v", P, P)[:, None] * T + np.einsum("kta,kta->k", tau, tau)[None, :]
        e += 2.0 * P @ np.einsum("ktba,ktb->ka", R, tau).T  # 2 p . sum_t R^T tau
        B = np.concatenate([R.reshape(K, T, 9), tau], axis=2)  # (K, T, 12)
        block = max(1, min(T, _BLOCK_VALUES // max(12 * nv, 1)))
        for t0 in range(0, T, block):
            ts = slice(t0, min(t0 + block, T))
            Q = np.swapaxes(X[ts, vertices] - c[ts, None, :], 0, 1)  # (v, b, 3)
            e += np.einsum("vta,vta->v", Q, Q)[:, None]
            Y = np.empty(Q.shape[:2] + (12,))
            Y[:, :, :9] = (Q[:, :, :, None] * P[:, None, None, :]).reshape(nv, -1, 9)
            Y[:, :, 9:] = Q
            e -= 2.0 * (Y.reshape(nv, -1) @ np.ascontiguousarray(B[:, ts].reshape(K, -1).T))
        return np.maximum(e, 0.0) / T

    def face_costs(self, faces_idx, R, t) -> np.ndarray:
        """``(len(faces_idx), K)`` data cost ``(a_f / A) r_f(k) (1000 / d)^2 / 3`` of every listed face."""
        if self.face_moments is not None:
            # The expanded square of vertex_residuals is linear in the moments: with the table,
            # every face's costs are one product with the parts' coefficients (no per-vertex rows).
            C = self._residual_coefficients(R, t)
            return (self.face_moments[faces_idx] @ C) * (self.scale / (self.total_area * self.T))
        tri = self.F[faces_idx]
        verts, inv = np.unique(tri.ravel(), return_inverse=True)
        e = self.vertex_residuals(verts, R, t)
        w = np.repeat(self.area[faces_idx] / (3.0 * self.total_area) * self.scale, 3)
        inc = sp.csr_matrix((w, (np.repeat(np.arange(len(faces_idx)), 3), inv.ravel())), shape=(len(faces_idx), len(verts)))
        return np.asarray(inc @ e)

    def boundary_total(self, labels) -> float:
        p = self.graph.pairs
        return float(self.pair_weight[labels[p[:, 0]] != labels[p[:, 1]]].sum())

    def energy(self, labels, n_parts: int | None = None) -> float:
        """``E(L)`` with every part's best rigid motion fitted (the quantity :func:`refine` lowers)."""
        K = int(labels.max()) + 1 if n_parts is None else n_parts
        _, _, sq = self.fit(labels, K, residuals=True)
        return self.data_total(sq) + self.boundary_total(labels)


class _ActiveMoments:
    """Rigid fits and data costs of labellings that differ only on the active faces.

    A fixed face's contribution to its part's moments never changes, so it is summed once
    (:meth:`RigidEnergy.summed_moments`, one pass over the frames); every later fit adds the
    active faces' share, and the data costs are needed on the active faces only. On a band of a
    large mesh that makes a round cost the band, not the mesh. The active faces' share comes
    from the per-face table when :class:`RigidEnergy` keeps one, else from their vertices'
    centred positions (``corner`` maps vertices to faces): the ``p q_t^T`` moments are formed
    inside the fits' and the costs' matrix products, a third of a moment table's memory.
    """

    def __init__(self, en: RigidEnergy, labels, active_faces, K: int, verts=None):
        self.en, self.K, self.active_faces = en, K, active_faces
        fixed = np.ones(len(labels), dtype=bool)
        fixed[active_faces] = False
        fixed = np.flatnonzero(fixed)
        if verts is None:
            self.rows, self.corner = en.face_moments[active_faces], None
            self.base = en.part_moments(fixed, labels[fixed], K)
            return
        index = np.zeros(en.X.shape[1], dtype=np.int64)
        index[verts] = np.arange(len(verts))
        self.corner = en.corners(active_faces, len(verts), index)
        T, nv = en.T, len(verts)
        self.P = en.X[0, verts] - en._p_mean
        self.Q = np.empty((nv, 3 * T))  # frame-major (t, b) columns, as in the moments
        block = max(1, _BLOCK_VALUES // (6 * T))
        for v0 in range(0, nv, block):
            self.Q[v0:v0 + block] = en.centred(verts[v0:v0 + block])[1].reshape(-1, 3 * T)
        self.PP = np.einsum("va,va->v", self.P, self.P)
        self.QQ = np.einsum("vta,vta->vt", self.Q.reshape(nv, T, 3), self.Q.reshape(nv, T, 3))
        S = sp.csr_matrix((np.ones(len(fixed)), (labels[fixed], np.arange(len(fixed)))), shape=(K, len(fixed)))
        self.base = en.summed_moments(S @ en.corners(fixed, en.X.shape[1]))

    @classmethod
    def build(cls, en: RigidEnergy, labels, active_faces, K: int):
        """The helper, or None if the active faces' vertex positions would exceed ``_ACTIVE_VALUES``."""
        if en.face_moments is not None:
            return cls(en, labels, active_faces, K)
        verts = np.unique(en.F[active_faces])
        if len(verts) * (5 + 4 * en.T) > _ACTIVE_VALUES:
            return None
        return cls(en, labels, active_faces, K, verts)

    def fit(self, active_labels):
        """``(R, t, sq)`` of :meth:`RigidEnergy.fit` for the labelling with ``active_labels`` on the active faces."""
        n, K, T = len(self.active_faces), self.K, self.en.T
        if self.corner is None:
            return self.en.fit_moments(self.base + np.asarray(_one_hot(active_labels, np.arange(n), (K, n)) @ self.rows))
        S = sp.csr_matrix((np.ones(n), (active_labels, np.arange(n))), shape=(K, n))
        S = S @ self.corner
        pq = (_times_p(S, self.P) @ self.Q).reshape(K, 3, T, 3).transpose(0, 2, 1, 3).reshape(K, -1)
        M = np.concatenate([np.asarray(S.sum(axis=1)), S @ self.P, (S @ self.PP)[:, None], S @ self.Q, S @ self.QQ, pq], axis=1)
        return self.en.fit_moments(self.base + M)

    def costs(self, R, t) -> np.ndarray:
        """``(len(active_faces), K)``: :meth:`RigidEnergy.face_costs` of the active faces."""
        en, K, T = self.en, self.K, self.en.T
        C = en._residual_coefficients(R, t)
        if self.corner is None:
            e = self.rows @ C
        else:
            # The q_t and p_a q_tb columns of all frames in one product: [C_q | C_pq for a = 0, 1, 2].
            Cq = np.concatenate([C[5:5 + 3 * T], C[5 + 4 * T:].reshape(T, 3, 3, K).transpose(0, 2, 1, 3).reshape(3 * T, 3 * K)], axis=1)
            P, nv = self.P, len(self.P)
            e = np.empty((nv, K))
            # In blocks of vertices: temporaries of a few MB, reused, instead of fresh ones of the band's size.
            block = max(1, _BLOCK_VALUES // (8 * K))
            for v0 in range(0, nv, block):
                v = slice(v0, min(v0 + block, nv))
                Y = self.Q[v] @ Cq
                Y[:, :K] += C[0] + P[v] @ C[1:4] + self.PP[v, None] * C[4] + self.QQ[v] @ C[5 + 3 * T:5 + 4 * T]
                e[v] = Y[:, :K] + np.einsum("va,vak->vk", P[v], Y[:, K:].reshape(-1, 3, K))
            e = np.asarray(self.corner @ e)
        return e * (en.scale / (en.total_area * en.T))


class _NodeGraph:
    """The faces that may move, with every fixed same-label patch contracted to one node.

    Expansions and the connectivity rule then run on a graph of band size however large the mesh:
    a fixed patch is connected through itself, so a label stays connected iff it is on this graph.
    """

    def __init__(self, graph: DualGraph, labels, active, pair_weight):
        m = graph.n_faces
        act = np.flatnonzero(active)
        n_act = len(act)
        node = np.full(m, -1, dtype=np.int64)
        node[act] = np.arange(n_act)
        i, j = graph.pairs[:, 0], graph.pairs[:, 1]
        if n_act < m:
            fixed = ~active
            same = fixed[i] & fixed[j] & (labels[i] == labels[j])
            n_patch, patch = graph.components(same)
            used = np.unique(patch[fixed])
            remap = np.full(n_patch, -1, dtype=np.int64)
            remap[used] = n_act + np.arange(len(used))
            node[fixed] = remap[patch[fixed]]
        N = int(node.max()) + 1
        a, b = node[i], node[j]
        keep = a != b
        lo, hi = np.minimum(a[keep], b[keep]), np.maximum(a[keep], b[keep])
        key, inv = np.unique(lo * N + hi, return_inverse=True)
        self.pairs = np.stack([key // N, key % N], axis=1)
        self.weight = np.bincount(inv, weights=pair_weight[keep], minlength=len(key))
        length = np.bincount(inv, weights=graph.edge_length[keep], minlength=len(key))
        self.node, self.active_faces, self.n_active, self.n_nodes = node, act, n_act, N
        self.node_label = np.zeros(N, dtype=np.int64)
        self.node_label[node] = labels
        self.graph = DualGraph(
            pairs=self.pairs,
            edge_vertices=np.zeros((len(key), 2), dtype=np.int64),
            edge_length=length,
            geod=np.ones(len(key)),
            face_area=np.bincount(node, weights=graph.face_area, minlength=N),
            centroids=np.zeros((N, 3)),
        )
        self.adjacency = self.graph.matrix(1.0)
        # Node -> its dual edges (CSR), so that a move looks at the edges of the nodes it may switch only.
        ends = self.pairs.T.ravel()
        self.edge_of = np.argsort(ends, kind="stable") % len(key)
        self.edge_start = np.concatenate([[0], np.cumsum(np.bincount(ends, minlength=N))])

    def edges_at(self, nodes) -> np.ndarray:
        """Sorted ids of the dual edges with an end in ``nodes``."""
        start = self.edge_start[nodes]
        count = self.edge_start[np.asarray(nodes) + 1] - start
        at = np.repeat(start - np.cumsum(count) + count, count) + np.arange(int(count.sum()))
        touched = np.zeros(len(self.pairs), dtype=bool)
        touched[self.edge_of[at]] = True
        return np.flatnonzero(touched)


def _candidates(ng: _NodeGraph, labels, K: int, rings: int, stale=None, previous=None) -> list:
    """Per label ``k < K``: the nodes (sorted) within ``rings`` dual rings of ``k``'s nodes.

    One breadth-first search per label (unit-weight Dijkstra stopped at ``rings``): the work is
    the nodes each label reaches, not ``rings`` products over the whole graph. With ``previous``
    (this function's answer for an earlier labelling) only the labels marked in ``stale (K,)
    bool``, those whose nodes changed since, are searched again: the others' answers stand.
    """
    from scipy.sparse.csgraph import dijkstra

    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(K + 1))
    out = [None] * K if previous is None else list(previous)
    for k in range(K) if previous is None else np.flatnonzero(stale).tolist():
        src = order[bounds[k]:bounds[k + 1]]
        if src.size == 0:
            out[k] = src
            continue
        d = dijkstra(ng.adjacency, directed=True, indices=src, min_only=True, limit=rings + 0.5)
        out[k] = np.flatnonzero(np.isfinite(d))
    return out


def _expansion(ng: _NodeGraph, labels, cost, alpha: int, nodes):
    """Best α-expansion of ``labels`` restricted to ``nodes`` (active, may take α, not α now).

    The move is submodular for the Potts term, so one s-t min cut solves it (Kolmogorov & Zabih
    2004): per edge ``A = w [L_p != L_q]``, ``B = C = w``, ``D = 0``.
    """
    import maxflow

    N = ng.n_nodes
    local = np.full(N, -1, dtype=np.int64)
    local[nodes] = np.arange(len(nodes))
    u = cost[nodes, alpha] - cost[nodes, labels[nodes]]
    # Only the edges at a movable node enter the move's energy.
    edges = ng.edges_at(nodes)
    p, q = ng.pairs[edges, 0], ng.pairs[edges, 1]
    w = ng.weight[edges]
    lp, lq = local[p], local[q]
    both = (lp >= 0) & (lq >= 0)
    # One end movable: its switch changes the edge from [L_p != L_q] to [alpha != L_q].
    for mov, other, lm in ((p, q, lp), (q, p, lq)):
        one = (lm >= 0) & (local[other] < 0)
        delta = w[one] * ((labels[other[one]] != alpha).astype(np.float64) - (labels[mov[one]] != labels[other[one]]))
        u += np.bincount(lm[one], weights=delta, minlength=len(nodes))
    bp, bq, bw = lp[both], lq[both], w[both]
    A = bw * (labels[p[both]] != labels[q[both]])
    # A + (C - A) x_p + (D - C) x_q + (B + C - A - D) (1 - x_p) x_q
    u += np.bincount(bp, weights=bw - A, minlength=len(nodes)) - np.bincount(bq, weights=bw, minlength=len(nodes))
    g = maxflow.Graph[float](len(nodes), len(bp))
    ids = g.add_nodes(len(nodes))
    g.add_edges(ids[bp], ids[bq], 2.0 * bw - A, np.zeros(len(bp)))
    g.add_grid_tedges(ids, np.maximum(u, 0.0), np.maximum(-u, 0.0))
    g.maxflow()
    take = g.get_grid_segments(ids)  # sink side: x = 1, switch to alpha
    return nodes[take]


def _connected(ng: _NodeGraph, labels, which) -> bool:
    """True if each of the labels ``which`` is one connected patch of the node graph."""
    sel = np.isin(labels, which)
    idx = np.flatnonzero(sel)
    loc = np.full(ng.n_nodes, -1, dtype=np.int64)
    loc[idx] = np.arange(len(idx))
    p, q = ng.pairs[:, 0], ng.pairs[:, 1]
    e = sel[p] & sel[q] & (labels[p] == labels[q])
    n_comp, _ = graph_components(len(idx), loc[p[e]], loc[q[e]])
    return n_comp == len(np.unique(labels[idx]))


def _merge_islands_of(ng: _NodeGraph, labels, which) -> np.ndarray:
    """:func:`nearrigid.merge_islands` of the node graph where only the labels ``which`` can be in pieces.

    The other labels are connected, so each of their neighbours of ``which``'s nodes is
    contracted to one node per label: a piece joins the neighbour label with the longest shared
    edge there as on the whole graph (the lengths to a label add up either way), at the cost
    of the moved labels, not of the graph. Nodes keep their order, so ties break the same way.
    """
    sel = np.isin(labels, which)
    idx = np.flatnonzero(sel)
    p, q = ng.pairs[:, 0], ng.pairs[:, 1]
    e = sel[p] | sel[q]
    p, q, length = p[e], q[e], ng.graph.edge_length[e]
    ring = np.unique(np.concatenate([p[~sel[p]], q[~sel[q]]]))
    ring_label, ring_node = np.unique(labels[ring], return_inverse=True)
    loc = np.full(ng.n_nodes, -1, dtype=np.int64)
    loc[idx] = np.arange(len(idx))
    loc[ring] = len(idx) + ring_node
    n = len(idx) + len(ring_label)
    a, b = loc[p], loc[q]
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    key, inv = np.unique(lo * n + hi, return_inverse=True)
    area = ng.graph.face_area
    sub = DualGraph(
        pairs=np.stack([key // n, key % n], axis=1),
        edge_vertices=np.zeros((len(key), 2), dtype=np.int64),
        edge_length=np.bincount(inv, weights=length, minlength=len(key)),
        geod=np.ones(len(key)),
        face_area=np.concatenate([area[idx], np.bincount(ring_node, weights=area[ring], minlength=len(ring_label))]),
        centroids=np.zeros((n, 3)),
    )
    out = labels.copy()
    out[idx] = merge_islands(sub, np.concatenate([labels[idx], ring_label]))[:len(idx)]
    return out


def _node_energy(ng: _NodeGraph, labels, cost) -> float:
    p, q = ng.pairs[:, 0], ng.pairs[:, 1]
    na = ng.n_active
    return float(cost[np.arange(na), labels[:na]].sum() + ng.weight[labels[p] != labels[q]].sum())


def _energy_change(ng: _NodeGraph, old, new, cost) -> float:
    """``_node_energy(new) - _node_energy(old)`` from the nodes that changed and their edges only."""
    changed = np.flatnonzero(old != new)
    act = changed[changed < ng.n_active]
    d = cost[act, new[act]].sum() - cost[act, old[act]].sum()
    e = ng.edges_at(changed)
    p, q = ng.pairs[e, 0], ng.pairs[e, 1]
    cut = (new[p] != new[q]).astype(np.float64) - (old[p] != old[q])
    return float(d + ng.weight[e] @ cut)


def _sweeps(ng: _NodeGraph, labels, cost, K: int, rings: int, max_sweeps: int, keep_all: bool):
    """α-expansion sweeps over all labels; a move is kept if, made connected, it lowers the energy."""
    current = _node_energy(ng, labels, cost)
    moves = 0
    # Islands are merged near the moved labels only when every other label is one patch.
    n_pieces, _ = ng.graph.label_components(labels)
    whole = n_pieces == np.count_nonzero(np.bincount(labels))
    cand, stale = None, None
    for _ in range(max_sweeps):
        cand = _candidates(ng, labels, K, rings, stale, cand)
        stale = np.zeros(K, dtype=bool)  # labels whose nodes change in this sweep
        changed = False
        # Largest parts first: an order that does not depend on how the input numbers faces or parts.
        for alpha in np.argsort(-np.bincount(labels, weights=ng.graph.face_area, minlength=K), kind="stable").tolist():
            col = cand[alpha]
            nodes = col[(col < ng.n_active) & (labels[col] != alpha)]
            if nodes.size == 0:
                continue
            flip = _expansion(ng, labels, cost, alpha, nodes)
            if flip.size == 0:
                continue
            new = labels.copy()
            new[flip] = alpha
            which = np.union1d(labels[flip], alpha)
            merged = not _connected(ng, new, which)
            if merged:
                new = _merge_islands_of(ng, new, which) if whole else merge_islands(ng.graph, new)
            if new.max() >= K or (keep_all and np.count_nonzero(np.bincount(new, minlength=K)) < K):
                continue
            if np.any(new[ng.n_active:] != labels[ng.n_active:]):
                continue  # made connected by handing a fixed patch to a neighbour: fixed faces keep their part
            delta = _energy_change(ng, labels, new, cost)
            if delta < -REFINE_RTOL * max(abs(current), 1.0):
                moved = labels != new
                stale[labels[moved]] = stale[new[moved]] = True
                labels, current, changed = new, current + delta, True
                whole = whole or merged
                moves += 1
        if not changed:
            break
    return labels, moves


def refine(frames, faces, labels, *, D=None, graph: DualGraph | None = None, lam: float = REFINE_LAMBDA,
           alpha: float = REFINE_ALPHA, active=None, reach: float = REFINE_REACH,
           max_iterations: int = REFINE_MAX_ITERATIONS, max_sweeps: int = REFINE_MAX_SWEEPS,
           energy: RigidEnergy | None = None) -> Refinement:
    """Move part boundaries to where the parts move most rigidly (a global rigid-fit energy).

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose.
    faces : (m, 3) int64
    labels : (m,) int64
        Starting parts (e.g. :func:`nearrigid.segment`'s), ``0..K-1``.
    D : (E,) float64, optional
        Eq. 4 per dual edge of ``graph``; zeros (a plain length-weighted Potts term) if omitted.
    graph : DualGraph, optional
        :func:`nearrigid.dual_graph` of ``(frames[0], faces)``.
    lam : float
        Dimensionless weight of the boundary term (:class:`RigidEnergy`).
    alpha : float
        Weight of the deformation factor in ``c_ij``.
    active : (m,) bool, optional
        Faces that may change part (default all); the others keep theirs (a band on a fine mesh).
    reach : float
        How far, as a fraction of ``sqrt(area)``, a part may grow in one sweep.
    max_iterations, max_sweeps : int
        Rounds of (rigid fits, expansion sweeps) and sweeps per round.
    energy : RigidEnergy, optional
        Reuse one built for the same mesh.

    Returns
    -------
    Refinement

    Notes
    -----
    Minimises ``E(L) = sum_f a_f r_f(L_f) + lambda sum_(i,j) l_ij c_ij [L_i != L_j]`` (see
    :class:`RigidEnergy` for the normalisation), ``r_f(k)`` the mean over frames and over f's
    vertices of ``||R_k^t x + t_k^t - x^t||^2`` under part ``k``'s area-weighted best rigid motion,
    ``c_ij`` the Eq. 8 capacity made cheap where ``D_ij`` is large. Block coordinate descent: the
    weighted Kabsch fit is the exact minimiser over the motions for fixed labels, each accepted
    α-expansion lowers ``E`` for fixed motions (moves are made connected with
    :func:`nearrigid.merge_islands` first and kept only if ``E`` still falls), so ``E`` never rises
    (with ``active`` all faces). A face may take the labels within ``reach`` of it. No label is
    lost: the part count stays ``K``. Inputs are not modified.
    """
    X, F = _validate.as_mesh_animation(frames, faces)
    L = _validate.as_labels(labels, len(F)).copy()
    K = int(L.max()) + 1
    graph = dual_graph(X[0], F) if graph is None else graph
    D = np.zeros(graph.n_edges) if D is None else np.asarray(D, dtype=np.float64)
    en = RigidEnergy(X, F, graph, D, lam, alpha) if energy is None else energy
    act = np.ones(len(F), dtype=bool) if active is None else np.asarray(active, dtype=bool)
    step = float(np.median(graph.geod)) if graph.n_edges else 1.0
    rings = int(np.clip(np.ceil(reach * np.sqrt(en.total_area) / max(step, np.finfo(np.float64).tiny)), 1, 64))
    history, moves = [], 0
    # The fixed faces keep their labels, so the node graph and their share of the fits are built once.
    ng = _NodeGraph(graph, L, act, en.pair_weight) if act.any() else None
    am = _ActiveMoments.build(en, L, ng.active_faces, K) if ng is not None else None

    def fit(labels):
        return am.fit(labels[ng.active_faces]) if am is not None else en.fit(labels, K, residuals=True)

    R, t, sq = fit(L)
    history.append(en.data_total(sq) + en.boundary_total(L))
    node_label = ng.node_label.copy() if ng is not None else None
    for _ in range(max_iterations):
        if ng is None:
            break
        cost = am.costs(R, t) if am is not None else en.face_costs(ng.active_faces, R, t)
        node_label, m = _sweeps(ng, node_label, cost, K, rings, max_sweeps, keep_all=True)
        moves += m
        if m == 0:
            break
        L = node_label[ng.node]
        R, t, sq = fit(L)
        history.append(en.data_total(sq) + en.boundary_total(L))
    log.debug("refinement: %d moves, E %s", moves, " -> ".join(f"{e:.4g}" for e in history))
    return Refinement(labels=L, energy=np.asarray(history), R=R, t=t, moves=moves)
