"""Deformation transfer (Sumner & Popović 2004) and its variant-pose correction (Lee et al. 2006, Sec. 5).

The source animation's per-face deformation gradients ``S`` (Eq. 1-3) are imposed on a target
mesh through a triangle correspondence, and the target vertex positions that best realise them
are found by sparse least squares. :class:`DeformationTransfer` builds and factors the normal
equations once for a target reference mesh and a correspondence; every frame is then two
triangular solves. :func:`transfer` drives it over an animation and, given a segmentation of the
source, applies the per-part rotation ``P`` of Eq. 9 so that source and target may have
different reference poses.
"""

from __future__ import annotations

import logging
import time
from typing import Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

from .. import validate as _validate
from ..constants import SEAM_FACE_WEIGHT
from ..paper.dual_graph import dual_graph
from ..paper.gradients import degenerate_faces, frame_gradients, reference_frames_inverse
from ..geometry import face_normals, kabsch_rotation
from .smooth_rotations import smooth_rotations

log = logging.getLogger(__name__)

__all__ = [
    "DeformationTransfer",
    "transfer",
    "carry_labels",
    "part_rotations",
    "rigid_motions",
    "require_one_piece",
]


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


def require_one_piece(n_vertices: int, F: np.ndarray, name: str = "target_F") -> None:
    """Raise :class:`InputError` unless the faces ``F`` form one piece (through shared vertices).

    Parameters
    ----------
    n_vertices : int
    F : (m, 3) int64
    name : str
        Named in the message.

    Notes
    -----
    The Sec. 5 correction turns faces, not pieces: a second piece (an eye, a separate hoof) would
    be turned about its own centroid and left where it was, detached from the body it belongs to.
    Vertices no face uses are not pieces.
    """
    F = np.asarray(F, dtype=np.int64)
    used = np.unique(F)
    ring = sp.coo_matrix((np.ones(2 * len(F)), (np.r_[F[:, 0], F[:, 1]], np.r_[F[:, 1], F[:, 2]])),
                         shape=(n_vertices, n_vertices))
    _, comp = csgraph.connected_components(ring, directed=False)
    pieces = np.unique(comp[used]).size
    if pieces > 1:
        raise _validate.InputError(f"{name}: the variant-pose correction needs the target to be one connected piece, "
                                   f"got {pieces} separate pieces (use a plain transfer, or join the pieces)")


def rigid_motions(frames) -> tuple[np.ndarray, np.ndarray]:
    """Best rigid motion of every frame relative to ``frames[0]`` (Kabsch over the vertices).

    Parameters
    ----------
    frames : (T, n, 3) float64

    Returns
    -------
    R : (T, 3, 3) float64
        Rotations with ``frames[t] ~ frames[0] @ R[t].T + b[t]``.
    b : (T, 3) float64
    """
    X = _validate.as_frames(frames, min_frames=1)
    c = X.mean(axis=1)
    X0 = X[0] - c[0]
    H = np.einsum("vi,tvj->tij", X0, X - c[:, None, :])
    R = kabsch_rotation(H)
    b = c - np.einsum("tij,j->ti", R, c[0])
    return R, b


def carry_labels(correspondence, source_labels, n_target_faces: int) -> np.ndarray:
    """Part labels on the target: each target face takes the majority label of its source faces.

    Parameters
    ----------
    correspondence : (k, 2) int64
        (source_face, target_face) pairs; every target face appears at least once.
    source_labels : (m_s,) int64
    n_target_faces : int

    Returns
    -------
    labels : (m_t,) int64
        Values are the source's label values (not renumbered), so part ``i`` on the target is part
        ``i`` on the source. Ties go to the smaller label.
    """
    src_labels = np.asarray(source_labels)
    C = _as_correspondence(correspondence, src_labels.shape[0], n_target_faces)
    lab = src_labels[C[:, 0]].astype(np.int64)
    pairs, counts = np.unique(np.stack([C[:, 1], lab], axis=1), axis=0, return_counts=True)
    # Sort by target face, then count descending, then label ascending: the first row per face wins.
    order = np.lexsort((pairs[:, 1], -counts, pairs[:, 0]))
    pairs = pairs[order]
    first = np.ones(len(pairs), dtype=bool)
    first[1:] = pairs[1:, 0] != pairs[:-1, 0]
    out = np.empty(n_target_faces, dtype=np.int64)
    out[pairs[first, 0]] = pairs[first, 1]
    return out


def part_rotations(source_V, source_F, target_V, target_F, correspondence, source_labels):
    """Per-part rotation ``P`` taking the target's reference normals onto the source's (Sec. 5).

    Parameters
    ----------
    source_V : (n_s, 3) float64
        Source reference pose.
    source_F : (m_s, 3) int64
    target_V : (n_t, 3) float64
        Target reference pose.
    target_F : (m_t, 3) int64
    correspondence : (k, 2) int64 or None
        (source_face, target_face) pairs; ``None`` is the identity (same connectivity).
    source_labels : (m_s,) int64
        Source segmentation, ``0..K-1``.

    Returns
    -------
    P : (K, 3, 3) float64
        ``P[i] @ n_t ~ n_s`` for the corresponding face normals of part ``i`` (a proper rotation).
    target_labels : (m_t,) int64
        The source labels carried to the target (:func:`carry_labels`).

    Notes
    -----
    Besl & McKay's closed form (Kabsch) on unit face normals, each pair weighted by the target
    face's area, with the pairs of a part being those whose *target* face carries that part's
    label. Seam faces (a dual-graph neighbour on the target carries another label) vote with the
    reduced weight ``SEAM_FACE_WEIGHT``: they are stretched across the joint and follow neither
    part (on the bent jointed tube of the tests, voting fully they pull the fit 4-5 degrees off
    the bend), but on the small parts of a real character they are much of the part (see the
    constant for the measurements). Normals alone fix a rotation only when a part's normals span
    at least two directions; for a flat part the spin about its normal is arbitrary (logged as a
    warning).
    """
    Vs = _validate.as_vertices(source_V, "source_V")
    Fs = _validate.as_faces(source_F, len(Vs), "source_F")
    Vt = _validate.as_vertices(target_V, "target_V")
    Ft = _validate.as_faces(target_F, len(Vt), "target_F")
    labels_s = _validate.as_labels(source_labels, len(Fs), "source_labels")
    C = _as_correspondence(correspondence, len(Fs), len(Ft))
    K = int(labels_s.max()) + 1
    labels_t = carry_labels(C, labels_s, len(Ft))
    ns, _ = face_normals(Vs, Fs)
    nt, at = face_normals(Vt, Ft)
    part = labels_t[C[:, 1]]
    pairs = dual_graph(Vt, Ft).pairs
    seam = np.zeros(len(Ft), dtype=bool)
    seam[pairs[labels_t[pairs[:, 0]] != labels_t[pairs[:, 1]]].ravel()] = True
    w = (at * np.where(seam, SEAM_FACE_WEIGHT, 1.0))[C[:, 1]]
    H = np.zeros((K, 3, 3))
    np.add.at(H, part, w[:, None, None] * nt[C[:, 1]][:, :, None] * ns[C[:, 0]][:, None, :])
    P = kabsch_rotation(H)
    # Parts the correspondence never reached on the target get no correction.
    empty = np.bincount(part, minlength=K) == 0
    P[empty] = np.eye(3)
    sv = np.linalg.svd(H[~empty], compute_uv=False)
    flat = sv[:, 1] <= 1e-3 * np.maximum(sv[:, 0], np.finfo(np.float64).tiny)
    if flat.any():
        log.warning("part_rotations: %d part(s) are nearly flat; their spin about the normal is undetermined", int(flat.sum()))
    return P, labels_t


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
        n, k = len(Vt), len(C)
        self.target_V, self.target_F, self.correspondence = Vt, Ft, C
        self.n_source_faces = int(C[:, 0].max()) + 1 if n_source_faces is None else int(n_source_faces)

        Vinv, _ = reference_frames_inverse(Vt, Ft)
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
        self.weights = w

        # Per pair the gradient is sum_l x_{v_l} b_l^T with b = (-(r1+r2), r1, r2), r_i rows of E^+.
        r = Vinv[C[:, 1], :2, :]
        B = np.stack([-(r[:, 0] + r[:, 1]), r[:, 0], r[:, 1]], axis=1)  # (k, 3 corners, 3)
        verts = Ft[C[:, 1]]  # (k, 3)
        coef = w[:, None, None] * np.einsum("pki,pli->pkl", B, B)
        A = sp.coo_matrix(
            (coef.ravel(), (np.repeat(verts, 3, axis=1).ravel(), np.tile(verts, (1, 3)).ravel())), shape=(n, n)
        ).tocsr()
        A.sum_duplicates()

        # Right-hand side: vertex v gets sum_p w_p sum_{l: v_l = v} S_s P_t b_l. With q = P_t b_l
        # fixed, it is linear in the source gradients: rhs[v, i] = sum_{s, j} Z[v, (s, j)] S_s[i, j],
        # one sparse product per batch of frames instead of gathering (T, k, 3, 3) arrays.
        if corrections is None:
            Q = B
        else:
            P = np.asarray(corrections, dtype=np.float64)
            if P.shape != (len(Ft), 3, 3) or not np.all(np.isfinite(P)):
                raise _validate.InputError(f"corrections: expected finite ({len(Ft)}, 3, 3), got {P.shape}")
            Q = np.einsum("pij,plj->pli", P[C[:, 1]], B)
        m_s = self.n_source_faces
        self._Z = sp.coo_matrix(
            ((w[:, None, None] * Q).ravel(),
             (np.repeat(verts, 3, axis=1).ravel(), (3 * C[:, 0, None, None] + np.arange(3)[None, None, :]).repeat(3, 1).ravel())),
            shape=(n, 3 * m_s),
        ).tocsr()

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
        self._comp_centroid = self._avg @ Vt
        if len(keep) > 1:
            log.info("DeformationTransfer: target system has %d connected components, each pinned separately", len(keep))
        if len(self._inactive):
            log.warning("DeformationTransfer: %d target vertices are touched by no usable face; they move rigidly",
                        len(self._inactive))
        Aff = A[self._free][:, self._free].tocsc()
        self._lu = spla.splu(Aff, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                             options={"SymmetricMode": True})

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


#: ``correction`` values of :func:`transfer` (with ``source_labels``).
CORRECTIONS = ("smooth", "parts")


def transfer(source_frames, source_faces, target_V, target_F, correspondence=None, source_labels=None, *,
             correction: str = "smooth", weights: str = "area", translation: str = "rigid", batch: int = 1,
             progress: Callable[[int, int], None] | None = None, timings: dict | None = None,
             correction_out: dict | None = None) -> np.ndarray:
    """Transfer a source animation onto a target mesh (Sumner & Popović 2004; Lee et al. 2006, Eq. 9).

    Parameters
    ----------
    source_frames : (T, n_s, 3) float64
        ``source_frames[0]`` is the source reference pose; gradients are taken relative to it.
    source_faces : (m_s, 3) int64
    target_V : (n_t, 3) float64
        Target reference pose.
    target_F : (m_t, 3) int64
    correspondence : (k, 2) int64, optional
        (source_face, target_face) pairs (:mod:`nearrigid.transfer.correspondence`); ``None`` is the
        identity for meshes with the same connectivity.
    source_labels : (m_s,) int64, optional
        A segmentation of the source into near-rigid parts. When given, the variant-pose mode of
        Sec. 5 is used: per part, the rotation ``P`` aligning the target's reference normals to the
        source's (:func:`part_rotations`) is composed into each face's source gradient.
    correction : {"smooth", "parts"}
        With ``source_labels``: ``"parts"`` turns every face of a part by the part's ``P`` (Eq. 9
        as written); ``"smooth"`` blends those rotations across the part boundaries first
        (:func:`nearrigid.transfer.smooth_rotations.smooth_rotations`), so no boundary is a seam.
    weights : {"uniform", "area"}
        See :class:`DeformationTransfer`.
    translation : {"rigid", "fixed"}
        ``"rigid"``: each frame, the target's vertex centroid follows the best rigid motion of the
        whole source relative to its reference (:func:`rigid_motions`), so a rigidly moving source
        gives the same rigid motion of the target. ``"fixed"``: the target's centroid stays where it
        is in the target reference.
    batch : int
        Frames solved together (one multi-column triangular solve). 1 is as fast as any on the
        horse -> camel case (larger right-hand sides fall out of cache) and reports every frame.
    progress : callable, optional
        ``progress(done, total)`` after each batch, i.e. after every frame by default.
    timings : dict, optional
        If given, filled with seconds: ``setup`` (gradients of the source reference, Sec. 5
        rotations), ``factor`` (building and factoring the system) and ``solve`` (all frames).
    correction_out : dict, optional
        With ``source_labels``, filled with the Sec. 5 rotations used: ``P`` ``(K, 3, 3)`` and
        ``target_labels`` ``(m_t,)`` as :func:`part_rotations` returns them.

    Returns
    -------
    X : (T, n_t, 3) float64
        The target in every source frame, in the target's vertex order. Without ``source_labels``,
        ``X[0]`` is the target reference; with them, ``X[0]`` is the target moved into the source's
        reference pose part by part.

    Notes
    -----
    Eq. 9 asks for ``P_tj x S_sj`` per face. Take a part whose target reference is the source part
    rotated by ``P^T`` (``P`` maps target normals onto source normals) and a source deformation
    ``S`` of that part. The target must first be turned into the source's orientation, ``P``, and
    then deformed like the source, ``S``: the target gradient is ``S @ P`` in column-vector
    notation. Composing the other way, ``P @ S``, would apply the source's deformation along the
    target's misaligned axes (e.g. bend a foreleg that points down on the source but forward on the
    target about the wrong axis). Eq. 9's ``P x S`` is read as "P, then S", i.e. ``S @ P`` here.
    """
    X = _validate.as_frames(source_frames, "source_frames", min_frames=1)
    Fs = _validate.as_faces(source_faces, X.shape[1], "source_faces")
    Vt = _validate.as_vertices(target_V, "target_V")
    Ft = _validate.as_faces(target_F, len(Vt), "target_F")
    if translation not in ("rigid", "fixed"):
        raise _validate.InputError(f"translation: expected 'rigid' or 'fixed', got {translation!r}")
    if correction not in CORRECTIONS:
        raise _validate.InputError(f"correction: expected one of {', '.join(CORRECTIONS)}, got {correction!r}")
    C = _as_correspondence(correspondence, len(Fs), len(Ft))
    clock = time.perf_counter()
    Vinv, src_degenerate = reference_frames_inverse(X[0], Fs)
    pair_w = None
    if src_degenerate.any():
        log.warning("transfer: %d degenerate source faces are left out", int(src_degenerate.sum()))
        pair_w = (~src_degenerate[C[:, 0]]).astype(np.float64)
    corrections = None
    if source_labels is not None:
        require_one_piece(len(Vt), Ft)
        P, labels_t = part_rotations(X[0], Fs, Vt, Ft, C, source_labels)
        if correction_out is not None:
            correction_out.update(P=P, target_labels=labels_t)
        corrections = P[labels_t]
        if correction == "smooth":
            corrections = smooth_rotations(Vt, Ft, corrections)
    if translation == "rigid":
        R, b = rigid_motions(X)
    else:
        R, b = np.broadcast_to(np.eye(3), (len(X), 3, 3)), np.zeros((len(X), 3))
    t_setup = time.perf_counter()
    solver = DeformationTransfer(Vt, Ft, C, n_source_faces=len(Fs), corrections=corrections, weights=weights,
                                 pair_weights=pair_w)
    t_factor = time.perf_counter()
    T = len(X)
    out = np.empty((T, len(Vt), 3))
    batch = max(1, int(batch))
    for start in range(0, T, batch):
        stop = min(T, start + batch)
        S = np.stack([frame_gradients(Vinv, X[t], Fs) for t in range(start, stop)])
        out[start:stop] = solver.solve(S, motion=(R[start:stop], b[start:stop]))
        if progress is not None:
            progress(stop, T)
    if timings is not None:
        timings.update(setup=t_setup - clock, factor=t_factor - t_setup, solve=time.perf_counter() - t_factor)
    return out
