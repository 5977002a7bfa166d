"""The refinement's energy on one mesh: area-weighted rigid fits of parts, data costs, boundary weights.

``E(L) = sum_f a_f r_f(L_f) + lambda sum_(i,j) l_ij c_ij [L_i != L_j]`` (normalised as in
:class:`RigidEnergy`); :func:`nearrigid.refinement.refine.refine` lowers it, the part-count search
(:func:`nearrigid.refinement.split_merge.split_merge`) compares labellings by it.
"""

from __future__ import annotations

import functools
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..geometry import fit_weighted_rigid_motions, frame_means, kabsch_rotation
from ..paper.boundary import deformation_weight as _deformation_factor
from ..paper.dual_graph import DualGraph, robust_mean
from ..rigidity import bbox_diagonal
from . import moments as _moments
from .moments import MomentLayout, one_hot, times_p, vertex_moment_rows
from .params import RefineParams

#: Largest per-face moment table :class:`RigidEnergy` keeps (8 bytes each; a 3000-face coarse mesh of 50 frames needs 2M).
_MOMENT_VALUES = 6_000_000
#: Part moment rows :meth:`RigidEnergy.remembered_part_moments` keeps (5 kB each at 49 frames).
_REMEMBERED_PART_ROWS = 256


def _principal_diagonal(V) -> float:
    """Diagonal of the bounding box of ``V (n, 3)`` in its principal axes (rotation invariant)."""
    P = V - V.mean(axis=0)
    axes = np.linalg.eigh(P.T @ P)[1]
    Q = P @ axes
    return bbox_diagonal(Q)

@dataclass(frozen=True, eq=False)
class MomentTables:
    """The per-vertex and per-face moment tables of one mesh (:class:`~nearrigid.refinement.moments.MomentLayout` columns).

    Attributes
    ----------
    vertex : (n, 5 + 13 T) float64
        Every vertex with unit weight: sums of these rows are the per-vertex (Kavan) fits of the
        rigidity error.
    face : (m, 5 + 13 T) float64
        Every face's corners with weight ``a_f / 3``: sums of these rows are the area-weighted fits.
    """

    vertex: np.ndarray
    face: np.ndarray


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
    deformation_weight : float
        ``alpha``, the weight of the deformation factor in ``c_ij = (1 - alpha) + alpha avg(D) / (avg(D) + D_ij)``.
    vertex_table : (n, 5 + 13 T) float64, optional
        :attr:`tables` ``.vertex`` of another energy on the same frames (it depends on the frames
        only, not on the areas or weights): the tables then reuse it instead of summing it again.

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

    def __init__(self, frames, faces, graph: DualGraph, D, lam: float = RefineParams.lam,
                 deformation_weight: float = RefineParams.deformation_weight, vertex_table=None):
        self.X = frames
        self.F = faces
        self.graph = graph
        self.T = frames.shape[0]
        self.columns = MomentLayout(self.T)
        self.area = graph.face_area
        A = max(float(self.area.sum()), np.finfo(np.float64).tiny)
        d = _principal_diagonal(frames[0])
        self.scale = (1000.0 / d) ** 2 / 3.0
        self.total_area = A
        self.lam = float(lam)
        D = np.asarray(D, dtype=np.float64)
        alpha = deformation_weight
        c = (1.0 - alpha) + alpha * _deformation_factor(D, robust_mean(D))
        self.pair_weight = self.lam * graph.edge_length / np.sqrt(A) * c
        self.centre = frame_means(frames)  # (T, 3): each frame centred, which leaves residuals unchanged
        self.reference_mean = frames[0].mean(axis=0)
        self._part_rows: OrderedDict = OrderedDict()  # faces of a part (bytes) -> its moment row
        self._vertex_table = vertex_table

    def fit(self, labels, n_parts: int, residuals: bool = False):
        """Area-weighted Kabsch per part and frame: vertex ``v`` weighs ``sum a_f / 3`` over its faces in the part."""
        if self.face_moments is not None:
            out = self.fit_moments(self.part_moments(np.arange(len(labels)), labels, n_parts))
            return out if residuals else out[:2]
        F = self.F
        return fit_weighted_rigid_motions(self.X, np.repeat(labels, 3), F.ravel(), np.repeat(self.area / 3.0, 3), n_parts, residuals=residuals)

    @functools.cached_property
    def tables(self) -> MomentTables | None:
        """The mesh's :class:`MomentTables`, built on first use, or None on large meshes.

        The split/merge search fits dozens of labellings, candidate splits and every adjacent
        union of the same mesh: summing these rows per part replaces rebuilding the sparse
        vertex products of :func:`fit_weighted_rigid_motions` each time (moments add, so a
        union's are the sum of its parts'). Above ``_MOMENT_VALUES`` the table would cost more
        memory than the fits save, and :meth:`fit` keeps the direct path.
        """
        m, n = len(self.F), self.X.shape[1]
        if m * self.columns.width > _MOMENT_VALUES:
            return None
        V = self.vertex_rows(np.arange(n)) if self._vertex_table is None else self._vertex_table
        return MomentTables(vertex=V, face=np.asarray(self.corners(np.arange(m), n) @ V))

    @property
    def face_moments(self) -> np.ndarray | None:
        """``(m, 5 + 13 T)``: :attr:`tables` ``.face``, or None on large meshes."""
        tables = self.tables
        return None if tables is None else tables.face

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
        return self.X[0, vertices] - self.reference_mean, np.swapaxes(self.X[:, vertices] - self.centre[:, None, :], 0, 1)

    def vertex_rows(self, vertices) -> np.ndarray:
        """``(len(vertices), 5 + 13 T)``: moments of single vertices of unit weight (:class:`MomentLayout`)."""
        T = self.T
        vertices = np.asarray(vertices)
        nv = len(vertices)
        out = np.empty((nv, self.columns.width))
        # Whole rows in blocks of vertices: each block's writes are contiguous in the table.
        block = max(1, _moments.BLOCK_VALUES // (13 * T))
        for v0 in range(0, nv, block):
            P, Q = self.centred(vertices[v0:v0 + block])
            vertex_moment_rows(P, Q, out[v0:v0 + block])
        return out

    def summed_moments(self, S, vertices=None) -> np.ndarray:
        """``S @ vertex_rows(vertices)`` for a sparse ``S (K, len(vertices))`` of vertex weights, without those rows.

        One pass over the frames: what the fits of a large mesh's fixed faces need. ``vertices``
        (default: all, ``S (K, n)``) restricts the pass to a few of them, so a change of a few
        vertices' parts costs in proportion to those vertices, and weights may be negative.
        """
        S = sp.csr_matrix(S)
        S.sum_duplicates()
        cols = self.columns
        X = self.X if vertices is None else self.X[:, np.asarray(vertices)]
        K, n = S.shape
        P = X[0] - self.reference_mean
        M = np.empty((K, cols.width))
        M[:, cols.weight] = np.asarray(S.sum(axis=1)).ravel()
        M[:, cols.p] = S @ P
        M[:, cols.pp] = S @ np.einsum("va,va->v", P, P)
        W = times_p(S, P)
        Q = np.empty((n, 3))
        for t in range(self.T):
            np.subtract(X[t], self.centre[t], out=Q)
            M[:, cols.q_frame(t)] = S @ Q
            M[:, cols.qq_frame(t)] = S @ np.einsum("va,va->v", Q, Q)
            M[:, cols.pq_frame(t)] = (W @ Q).reshape(K, 9)
        return M

    def part_moments(self, faces_idx, part, n_parts: int) -> np.ndarray:
        """``(n_parts, 5 + 13 T)``: :attr:`face_moments` of ``faces_idx`` (increasing) summed by ``part`` (needs the table)."""
        return np.asarray(one_hot(part, faces_idx, (n_parts, len(self.F))) @ self.face_moments)

    def remembered_part_moments(self, faces_idx, part, n_parts: int) -> np.ndarray:
        """:meth:`part_moments`, each part's row remembered by the faces it sums.

        A search's settling refinements keep most parts whole and fixed, so their rows recur:
        only the parts whose faces are new are summed. A row of the sparse product adds its
        part's face rows in increasing face order into a zero, whatever the other rows are, so
        summing some parts alone gives their rows bit for bit.
        """
        faces_idx, part = np.asarray(faces_idx), np.asarray(part)
        order = np.argsort(part, kind="stable")  # per part, its faces in increasing order
        bounds = np.searchsorted(part[order], np.arange(n_parts + 1))
        sorted_faces = faces_idx[order]
        M = np.zeros((n_parts, self.columns.width))
        keys, missing = [None] * n_parts, []
        for k in range(n_parts):
            if bounds[k] == bounds[k + 1]:
                continue
            keys[k] = sorted_faces[bounds[k]:bounds[k + 1]].tobytes()
            row = self._part_rows.get(keys[k])
            if row is None:
                missing.append(k)
            else:
                self._part_rows.move_to_end(keys[k])
                M[k] = row
        if missing:
            sel = np.isin(part, missing)
            M[missing] = self.part_moments(faces_idx[sel], part[sel], n_parts)[missing]
            for k in missing:
                self._part_rows[keys[k]] = M[k].copy()
            while len(self._part_rows) > _REMEMBERED_PART_ROWS:
                self._part_rows.popitem(last=False)
        return M

    def fit_moments(self, M):
        """``(R, t, sq)`` of :func:`fit_weighted_rigid_motions` from summed moments ``M (K, 5 + 13 T)``.

        The columns are :class:`MomentLayout`'s (frame-centred positions), so the same formulas
        (and centring) as the direct fit.
        """
        T, K, cols = self.T, M.shape[0], self.columns
        total = M[:, cols.weight]
        count = np.maximum(total, np.finfo(np.float64).tiny)
        cP = M[:, cols.p] / count[:, None]
        cQ = M[:, cols.q].reshape(K, T, 3) / count[:, None, None]
        H = M[:, cols.pq].reshape(K, T, 3, 3) - total[:, None, None, None] * cP[:, None, :, None] * cQ[:, :, None, :]
        R = kabsch_rotation(H)
        trans = cQ + self.centre[None] - np.einsum("ktab,kb->kta", R, cP + self.reference_mean)
        sxx = M[:, cols.pp] - total * np.einsum("ka,ka->k", cP, cP)
        syy = M[:, cols.qq] - total[:, None] * np.einsum("kta,kta->kt", cQ, cQ)
        sq = (T * sxx + syy.sum(axis=1)) - 2.0 * np.einsum("ktab,ktba->k", R, H)
        return R, trans, np.maximum(sq, 0.0)

    def residual_coefficients(self, R, t) -> np.ndarray:
        """``(5 + 13 T, K)``: moments (:class:`MomentLayout`) times these are ``sum_t ||R_k p + tau_k - q_t||^2``."""
        K, T, cols = R.shape[0], self.T, self.columns
        c = self.centre
        tau = t - c[None, :, :] + np.einsum("ktab,b->kta", R, c[0])  # translation in centred coordinates
        C = np.empty((cols.width, K))
        C[cols.weight] = np.einsum("kta,kta->k", tau, tau)
        C[cols.p] = 2.0 * np.einsum("ktba,ktb->ak", R, tau)
        C[cols.pp] = T
        C[cols.q] = -2.0 * tau.reshape(K, -1).T
        C[cols.qq] = 1.0
        C[cols.pq] = -2.0 * np.swapaxes(R, 2, 3).reshape(K, -1).T  # p_a q_b pairs with R[b, a]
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
        block = max(1, min(T, _moments.BLOCK_VALUES // max(12 * nv, 1)))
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
            C = self.residual_coefficients(R, t)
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
