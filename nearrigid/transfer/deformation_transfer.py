"""The Sumner–Popović least squares of deformation transfer, factored once for a target (Sumner & Popović 2004).

:class:`DeformationTransfer` builds and factors the normal equations once for a target reference
mesh and a triangle correspondence; every frame is then two triangular solves.
:func:`nearrigid.transfer.transfer.transfer` drives it over an animation.
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

from .. import validate as _validate
from ..geometry import face_normals
from ..paper.gradients import degenerate_faces, reference_frames_inverse

log = logging.getLogger(__name__)

__all__ = ["DeformationTransfer"]


def _as_correspondence(correspondence, m_source: int | None, m_target: int) -> np.ndarray:
    """Validate an ``(k, 2)`` (source_face, target_face) array; ``None`` means identity."""
    if correspondence is None:
        if m_source is not None and m_source != m_target:
            raise _validate.InputError(
                f"correspondence: None means identity, which needs as many source faces as target faces; "
                f"got {m_source} source and {m_target} target faces (pass a marker correspondence)"
            )
        idx = np.arange(m_target, dtype=np.int64)
        return np.stack([idx, idx], axis=1)
    C = np.asarray(correspondence)
    if C.ndim != 2 or C.shape[1] != 2 or C.shape[0] == 0:
        raise _validate.InputError(f"correspondence: expected a non-empty (k, 2) array of face pairs, got shape {C.shape}")
    if not np.issubdtype(C.dtype, np.integer):
        raise _validate.InputError(f"correspondence: expected integer face indices, got dtype {C.dtype}")
    C = np.ascontiguousarray(C, dtype=np.int64)
    if C[:, 1].min() < 0 or C[:, 1].max() >= m_target:
        raise _validate.InputError(
            f"correspondence: target faces must be in [0, {m_target - 1}], got range [{C[:, 1].min()}, {C[:, 1].max()}]"
        )
    if C[:, 0].min() < 0 or (m_source is not None and C[:, 0].max() >= m_source):
        hi = "?" if m_source is None else m_source - 1
        raise _validate.InputError(
            f"correspondence: source faces must be in [0, {hi}], got range [{C[:, 0].min()}, {C[:, 0].max()}]"
        )
    missing = m_target - np.unique(C[:, 1]).size
    if missing:
        raise _validate.InputError(
            f"correspondence: every target face needs at least one source face; {missing} of {m_target} have none"
        )
    return C


def _pair_weights(Vt, Ft, C, weights, pair_weights) -> np.ndarray:
    """``(k,)`` weight of every pair: 1 or the target face's relative area, 0 on degenerate faces."""
    k = len(C)
    w = np.ones(k)
    if weights == "area":
        _, area = face_normals(Vt, Ft)
        w = area[C[:, 1]] / area.mean()
    w[degenerate_faces(Vt, Ft)[C[:, 1]]] = 0.0
    if pair_weights is not None:
        pw = np.asarray(pair_weights, dtype=np.float64)
        if pw.shape != (k,) or not np.all(np.isfinite(pw)) or pw.min() < 0:
            raise _validate.InputError(f"pair_weights: expected ({k},) finite non-negative weights, got shape {pw.shape}")
        w = w * pw
    return w


class DeformationTransfer:
    """Sumner–Popović least squares for one target reference mesh, factored once.

    Parameters
    ----------
    target_V : (n_t, 3) float64
        Target reference pose.
    target_F : (m_t, 3) int64
    correspondence : (k, 2) int64, optional
        (source_face, target_face) pairs, every target face at least once (Sumner's set ``M``);
        ``None`` is the identity (source and target share connectivity).
    n_source_faces : int, optional
        Number of source faces; checked against ``correspondence`` and the gradients.
    weights : {"uniform", "area"}
        ``"uniform"`` is Sumner's Eq. 7 (every pair counts once); ``"area"`` weights a pair by its
        target face's area (the Poisson form, less sensitive to uneven triangulations).
    corrections : (m_t, 3, 3) float64, optional
        Per target face matrix ``P`` applied before the source gradient: the pair ``(s, t)`` asks
        for ``S_s @ P_t`` (Eq. 9, see :func:`transfer`). Fixed for the whole animation, so folded
        into the right-hand-side operator here.
    pair_weights : (k,) float64, optional
        Extra non-negative weight per pair (e.g. 0 for pairs whose source face is degenerate).

    Notes
    -----
    Sumner's Eq. 7 minimises ``sum_j ||S_sj - T_tj||_F^2`` over the target's vertices and one free
    fourth vertex per face. Minimising over the free fourth vertex removes the normal column exactly
    (Botsch et al. 2006), leaving ``T_t = [x2-x1, x3-x1] E_t^+`` with ``E_t^+`` the first two rows
    of the reference frame inverse from :func:`nearrigid.paper.gradients.reference_frames_inverse`. The
    system ``G^T W G x = G^T W s`` is then a cotangent-Laplacian-like matrix in ``n_t`` unknowns,
    shared by the three coordinates.

    Translation is not determined by gradients. One vertex per connected component of the system
    (its lowest index) is pinned, the rest is factored once with ``splu``, and after each solve
    every component is shifted so that **its vertex centroid** lands where ``solve``'s
    ``motion=(R, b)`` sends the reference centroid: ``R c + b`` (by default ``c``, so results do not
    drift). Vertices touched by no usable face are moved by the same ``(R, b)``.
    """

    def __init__(self, target_V, target_F, correspondence=None, *, n_source_faces: int | None = None,
                 corrections=None, weights: str = "area", pair_weights=None):
        Vt = _validate.as_vertices(target_V, "target_V")
        Ft = _validate.as_faces(target_F, len(Vt), "target_F")
        C = _as_correspondence(correspondence, n_source_faces, len(Ft))
        if weights not in ("uniform", "area"):
            raise _validate.InputError(f"weights: expected 'uniform' or 'area', got {weights!r}")
        self.target_V, self.target_F, self.correspondence = Vt, Ft, C
        self.n_source_faces = int(C[:, 0].max()) + 1 if n_source_faces is None else int(n_source_faces)
        self.weights = w = _pair_weights(Vt, Ft, C, weights, pair_weights)
        # Per pair the gradient is sum_l x_{v_l} b_l^T with b = (-(r1+r2), r1, r2), r_i rows of E^+.
        Vinv, _ = reference_frames_inverse(Vt, Ft)
        r = Vinv[C[:, 1], :2, :]
        B = np.stack([-(r[:, 0] + r[:, 1]), r[:, 0], r[:, 1]], axis=1)  # (k, 3 corners, 3)
        verts = Ft[C[:, 1]]  # (k, 3)
        n = len(Vt)
        coef = w[:, None, None] * np.einsum("pki,pli->pkl", B, B)
        A = sp.coo_matrix(
            (coef.ravel(), (np.repeat(verts, 3, axis=1).ravel(), np.tile(verts, (1, 3)).ravel())), shape=(n, n)
        ).tocsr()
        A.sum_duplicates()
        self._Z = self._rhs_operator(B, verts, corrections)
        self._pin_components(A)
        Aff = A[self._free][:, self._free].tocsc()
        self._lu = spla.splu(Aff, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                             options={"SymmetricMode": True})

    def _rhs_operator(self, B, verts, corrections) -> sp.csr_matrix:
        """``Z (n_t, 3 m_s)`` with ``rhs = Z @ S``: the right-hand side, linear in the source gradients.

        Vertex v gets sum_p w_p sum_{l: v_l = v} S_s P_t b_l. With q = P_t b_l fixed, it is linear
        in the source gradients: rhs[v, i] = sum_{s, j} Z[v, (s, j)] S_s[i, j], one sparse product
        per batch of frames instead of gathering (T, k, 3, 3) arrays.
        """
        C, Ft, w = self.correspondence, self.target_F, self.weights
        if corrections is None:
            Q = B
        else:
            P = np.asarray(corrections, dtype=np.float64)
            if P.shape != (len(Ft), 3, 3) or not np.all(np.isfinite(P)):
                raise _validate.InputError(f"corrections: expected finite ({len(Ft)}, 3, 3), got {P.shape}")
            Q = np.einsum("pij,plj->pli", P[C[:, 1]], B)
        cols = (3 * C[:, 0, None, None] + np.arange(3)[None, None, :]).repeat(3, 1).ravel()
        return sp.coo_matrix(((w[:, None, None] * Q).ravel(), (np.repeat(verts, 3, axis=1).ravel(), cols)),
                             shape=(len(self.target_V), 3 * self.n_source_faces)).tocsr()

    def _pin_components(self, A) -> None:
        """Pin one vertex per connected component of ``A``; the component averages and centroids."""
        n = A.shape[0]
        diag = A.diagonal()
        scale = diag.max() if diag.size and diag.max() > 0 else 1.0
        active = diag > 1e-14 * scale
        graph = A.copy()
        graph.data = np.abs(graph.data) > 1e-14 * scale
        n_comp, comp = csgraph.connected_components(graph, directed=False)
        pinned = ~active
        first = np.full(n_comp, n, dtype=np.int64)
        idx = np.flatnonzero(active)
        np.minimum.at(first, comp[idx], idx)
        pinned[first[first < n]] = True
        self._free = np.flatnonzero(~pinned)
        self._inactive = np.flatnonzero(~active)
        # Component averaging (n_c, n) over active vertices, and the reference centroids.
        keep = np.unique(comp[idx])
        remap = np.full(n_comp, -1, dtype=np.int64)
        remap[keep] = np.arange(len(keep))
        self._comp = np.where(active, remap[comp], -1)
        counts = np.bincount(self._comp[idx], minlength=len(keep)).astype(np.float64)
        self._avg = sp.csr_matrix((1.0 / counts[self._comp[idx]], (self._comp[idx], idx)), shape=(len(keep), n))
        self._comp_centroid = self._avg @ self.target_V
        if len(keep) > 1:
            log.info("DeformationTransfer: target system has %d connected components, each pinned separately", len(keep))
        if len(self._inactive):
            log.warning("DeformationTransfer: %d target vertices are touched by no usable face; they move rigidly",
                        len(self._inactive))

    @property
    def n_target_vertices(self) -> int:
        return len(self.target_V)

    def solve(self, source_gradients, motion=None) -> np.ndarray:
        """Target vertex positions whose gradients best match the source gradients.

        Parameters
        ----------
        source_gradients : (m_s, 3, 3) or (T, m_s, 3, 3) float64
            Source deformation gradients of one frame or of several.
        motion : tuple of (3, 3) and (3,) arrays, or of (T, 3, 3) and (T, 3), optional
            Rigid motion ``(R, b)`` for the translation constraint: each component's vertex
            centroid ``c`` goes to ``R c + b``. Default identity.

        Returns
        -------
        X : (n_t, 3) or (T, n_t, 3) float64
        """
        S = np.asarray(source_gradients, dtype=np.float64)
        single = S.ndim == 3
        if single:
            S = S[None]
        if S.ndim != 4 or S.shape[2:] != (3, 3) or S.shape[1] != self.n_source_faces:
            raise _validate.InputError(
                f"source_gradients: expected ({self.n_source_faces}, 3, 3) or (T, {self.n_source_faces}, 3, 3), got {np.shape(source_gradients)}"
            )
        T = S.shape[0]
        n = self.n_target_vertices
        # Columns (t, i), rows (s, j): S[t, s, i, j].
        rhs = self._Z @ S.transpose(1, 3, 0, 2).reshape(3 * self.n_source_faces, 3 * T)
        X = np.zeros((n, 3 * T))
        X[self._free] = self._lu.solve(np.ascontiguousarray(rhs[self._free]))

        if motion is None:
            R = np.broadcast_to(np.eye(3), (T, 3, 3))
            b = np.zeros((T, 3))
        else:
            R = np.asarray(motion[0], dtype=np.float64).reshape(-1, 3, 3)
            b = np.asarray(motion[1], dtype=np.float64).reshape(-1, 3)
            if R.shape[0] != T or b.shape[0] != T:
                raise _validate.InputError(f"motion: expected one (R, b) per frame ({T}), got {R.shape[0]} and {b.shape[0]}")
        cur = (self._avg @ X).reshape(-1, T, 3)
        want = np.einsum("tij,cj->cti", R, self._comp_centroid) + b[None, :, :]
        act = self._comp >= 0
        X = X.reshape(n, T, 3)
        X[act] += (want - cur)[self._comp[act]]
        if len(self._inactive):
            X[self._inactive] = np.einsum("tij,vj->vti", R, self.target_V[self._inactive]) + b[None, :, :]
        X = np.ascontiguousarray(X.transpose(1, 0, 2))
        return X[0] if single else X
