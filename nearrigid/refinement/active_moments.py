"""Rigid fits and data costs of labellings that differ only on a band of active faces."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from . import moments as _moments
from .energy import RigidEnergy
from .moments import times_p

#: Largest table of band vertex positions :func:`nearrigid.refinement.refine.refine` builds (8 bytes
#: each; the band of the 1.08M-face horse, 49 frames, needs about 33M); above it the fits and costs
#: take the direct paths.
_ACTIVE_VALUES = 100_000_000


class ActiveMoments:
    """Rigid fits and data costs of labellings that differ only on the active faces.

    A fixed face's contribution to its part's moments never changes, so it is summed once
    (:meth:`RigidEnergy.summed_moments`, one pass over the frames); every later fit adds the
    active faces' share, and the data costs are needed on the active faces only. On a band of a
    large mesh that makes a round cost the band, not the mesh. The active faces' share comes
    from the per-face table when :class:`RigidEnergy` keeps one, else from their vertices'
    centred positions (``corner`` maps vertices to faces): the ``p q_t^T`` moments are formed
    inside the fits' and the costs' matrix products, a third of a moment table's memory.

    Build it with :meth:`build`.
    """

    def __init__(self, en: RigidEnergy, labels, active_faces, K: int, verts=None):
        self.en, self.K, self.active_faces = en, K, active_faces
        fixed = np.ones(len(labels), dtype=bool)
        fixed[active_faces] = False
        fixed = np.flatnonzero(fixed)
        if verts is None:
            # take: a row copy, faster than indexing; every face active (a whole refinement), the table
            # itself (a product's bits do not depend on where its rows are stored).
            every = len(active_faces) == len(labels)
            self.rows, self.corner = en.face_moments if every else en.face_moments.take(active_faces, axis=0), None
            self.base = en.remembered_part_moments(fixed, labels[fixed], K)
            return
        n = en.X.shape[1]
        index = np.zeros(n, dtype=np.int64)
        index[verts] = np.arange(len(verts))
        self.corner = en.corners(active_faces, len(verts), index)
        T, nv = en.T, len(verts)
        self.P = en.X[0, verts] - en.reference_mean
        self.Q = np.empty((nv, 3 * T))  # frame-major (t, b) columns, as in the moments
        block = max(1, _moments.BLOCK_VALUES // (6 * T))
        for v0 in range(0, nv, block):
            self.Q[v0:v0 + block] = en.centred(verts[v0:v0 + block])[1].reshape(-1, 3 * T)
        self.PP = np.einsum("va,va->v", self.P, self.P)
        self.QQ = np.einsum("vta,vta->vt", self.Q.reshape(nv, T, 3), self.Q.reshape(nv, T, 3))
        S = sp.csr_matrix((np.ones(len(fixed)), (labels[fixed], np.arange(len(fixed)))), shape=(K, len(fixed)))
        self.base = en.summed_moments(S @ en.corners(fixed, n))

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
            # The active faces' rows summed per part as one_hot(...) @ self.rows sums them (the
            # same faces in the same order, so the same bits), a part whose faces recur remembered.
            return self.en.fit_moments(self.base + self.en.remembered_part_moments(self.active_faces, active_labels, K))
        S = sp.csr_matrix((np.ones(n), (active_labels, np.arange(n))), shape=(K, n))
        S = S @ self.corner
        pq = (times_p(S, self.P) @ self.Q).reshape(K, 3, T, 3).transpose(0, 2, 1, 3).reshape(K, -1)
        M = np.concatenate([np.asarray(S.sum(axis=1)), S @ self.P, (S @ self.PP)[:, None], S @ self.Q, S @ self.QQ, pq], axis=1)
        return self.en.fit_moments(self.base + M)

    def costs(self, R, t) -> np.ndarray:
        """``(len(active_faces), K)``: :meth:`RigidEnergy.face_costs` of the active faces."""
        en, K = self.en, self.K
        C = en.residual_coefficients(R, t)
        if self.corner is None:
            e = self.rows @ C
        else:
            e = np.asarray(self.corner @ self._vertex_costs(C))
        return e * (en.scale / (en.total_area * en.T))

    def _vertex_costs(self, C) -> np.ndarray:
        """``(v, K)``: the band vertices' moments times the residual coefficients ``C``, formed in blocks."""
        K, cols = C.shape[1], self.en.columns
        T = cols.T
        # The q_t and p_a q_tb columns of all frames in one product: [C_q | C_pq for a = 0, 1, 2].
        Cq = np.concatenate([C[cols.q], C[cols.pq].reshape(T, 3, 3, K).transpose(0, 2, 1, 3).reshape(3 * T, 3 * K)], axis=1)
        P, nv = self.P, len(self.P)
        e = np.empty((nv, K))
        # In blocks of vertices: temporaries of a few MB, reused, instead of fresh ones of the band's size.
        block = max(1, _moments.BLOCK_VALUES // (8 * K))
        for v0 in range(0, nv, block):
            v = slice(v0, min(v0 + block, nv))
            Y = self.Q[v] @ Cq
            Y[:, :K] += C[cols.weight] + P[v] @ C[cols.p] + self.PP[v, None] * C[cols.pp] + self.QQ[v] @ C[cols.qq]
            e[v] = Y[:, :K] + np.einsum("va,vak->vk", P[v], Y[:, K:].reshape(-1, 3, K))
        return e
