"""The moment table of the rigid fits: its named columns and the sparse sums that build it.

A weighted Kabsch fit of a part needs only sums over its vertices of ``1, p, |p|^2, q_t,
|q_t|^2, p q_t^T`` (frame-centred positions). Those sums add, so a union's moments are the sum
of its parts' and a labelling's are one sparse product with a per-face or per-vertex table.
:class:`MomentLayout` names the table's columns; nothing else in the package indexes them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

#: Values per block of frames or vertices in the moment sums, the fits and the costs (8 bytes each).
BLOCK_VALUES = 4_000_000


@dataclass(frozen=True)
class MomentLayout:
    """Columns of a moment table for ``T`` frames: one row per vertex, face or part.

    Attributes
    ----------
    T : int
        Frames.

    Notes
    -----
    Columns, in order: ``weight`` (``sum w``), ``p`` (``sum w p``, 3), ``pp`` (``sum w |p|^2``),
    ``q`` (``sum w q_t``, ``3 T`` frame-major), ``qq`` (``sum w |q_t|^2``, ``T``) and ``pq``
    (``sum w p q_t^T``, ``9 T``, ``[t, a, b] = p_a q_b``), with ``p``, ``q_t`` the reference and
    frame positions, each frame centred (see :class:`nearrigid.refinement.energy.RigidEnergy`).
    """

    T: int

    weight = 0
    p = slice(1, 4)
    pp = 4

    @property
    def q(self) -> slice:
        return slice(5, 5 + 3 * self.T)

    def q_frame(self, t: int) -> slice:
        """Columns of ``sum w q_t`` of frame ``t``."""
        return slice(5 + 3 * t, 8 + 3 * t)

    @property
    def qq(self) -> slice:
        return slice(5 + 3 * self.T, 5 + 4 * self.T)

    def qq_frame(self, t: int) -> int:
        return 5 + 3 * self.T + t

    @property
    def pq(self) -> slice:
        return slice(5 + 4 * self.T, 5 + 13 * self.T)

    def pq_frame(self, t: int) -> slice:
        """Columns of ``sum w p q_t^T`` of frame ``t`` (9, row-major)."""
        return slice(5 + 4 * self.T + 9 * t, 14 + 4 * self.T + 9 * t)

    @property
    def width(self) -> int:
        """Columns of a row."""
        return 5 + 13 * self.T


def times_p(S, P) -> sp.csr_matrix:
    """``W (3K, n)`` with ``W[3k + a, v] = S[k, v] P[v, a]``: ``W @ Q`` is ``sum_v S_kv p q^T`` per part, no ``(n, 9)`` temporary."""
    C = sp.coo_matrix(S)
    return sp.csr_matrix(((C.data[:, None] * P[C.col]).ravel(), ((3 * C.row[:, None] + np.arange(3)).ravel(), np.repeat(C.col, 3))),
                         shape=(3 * S.shape[0], S.shape[1]))


def one_hot(rows, cols, shape) -> sp.csc_matrix:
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


def vertex_moment_rows(P, Q, out) -> None:
    """Fill ``out (v, width)`` with the moments of single vertices of unit weight.

    ``P (v, 3)`` reference and ``Q (v, T, 3)`` frame positions, both centred.
    """
    nv, T = Q.shape[0], Q.shape[1]
    cols = MomentLayout(T)
    out[:, cols.weight] = 1.0
    out[:, cols.p] = P
    out[:, cols.pp] = np.einsum("va,va->v", P, P)
    out[:, cols.q].reshape(nv, T, 3)[...] = Q
    out[:, cols.qq] = np.einsum("vta,vta->vt", Q, Q)
    np.multiply(P[:, None, :, None], Q[:, :, None, :], out=out[:, cols.pq].reshape(nv, T, 3, 3))
