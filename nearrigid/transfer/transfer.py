"""Deformation transfer (Sumner & Popović 2004) onto a target in another pose (Lee et al. 2006, Sec. 5).

The source animation's per-face deformation gradients ``S`` (Eq. 1-3) are imposed on a target
mesh through a triangle correspondence, and the target vertex positions that best realise them
are found by sparse least squares (:class:`nearrigid.transfer.deformation_transfer.DeformationTransfer`).
:func:`transfer` drives it over an animation. Given a segmentation of the source, source and
target may have different reference poses: either the source's reference is posed onto the
target through the source's own rig and the deformations are taken from there
(:mod:`nearrigid.transfer.posing`), or the per-part rotation ``P`` of Eq. 9 turns the target's
parts to the source's stance.
"""

from __future__ import annotations

import logging
import time
from typing import Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph

from .. import validate as _validate
from ..constants import POSE_AUTO_RESIDUAL, SEAM_FACE_WEIGHT
from ..paper.dual_graph import dual_graph
from ..paper.gradients import frame_gradients, reference_frames_inverse
from ..rigidity import bbox_diagonal
from ..geometry import face_normals, kabsch_rotation
from .deformation_transfer import DeformationTransfer, _as_correspondence
from .posing import pose_source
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


#: ``correction`` values of :func:`transfer` (with ``source_labels``).
CORRECTIONS = ("posed", "smooth", "parts", "auto")


def _sec5_corrections(X0, Fs, Vt, Ft, C, labels, correction, correction_out):
    """Per target face rotation of Eq. 9: the part's ``P``, blended across part boundaries for ``smooth``."""
    require_one_piece(len(Vt), Ft)
    P, labels_t = part_rotations(X0, Fs, Vt, Ft, C, labels)
    if correction_out is not None:
        correction_out.update(P=P, target_labels=labels_t)
    corrections = P[labels_t]
    if correction == "smooth":
        corrections = smooth_rotations(Vt, Ft, corrections)
    return corrections


def _posed_reference(X, Fs, Vt, Ft, C, labels, correction_out, auto: bool = False):
    """The source's reference posed onto the target (:func:`nearrigid.transfer.posing.pose_source`).

    With ``auto``, ``None`` when the posed source stays farther than ``POSE_AUTO_RESIDUAL`` of
    the target's diagonal from it: a character of other proportions, not this one in another pose.
    """
    labels = _validate.as_labels(labels, len(Fs), "source_labels")  # parts 0..K-1, as the Sec. 5 rotations number them
    pose = pose_source(X, Fs, Vt, Ft, C, labels, seed=True)
    if auto and pose.residual > POSE_AUTO_RESIDUAL * bbox_diagonal(Vt):
        log.info("transfer: the posed source stays %.3g %% of the diagonal from the target; using the Sec. 5 "
                 "correction (smooth)", 100.0 * pose.residual / bbox_diagonal(Vt))
        return None
    if correction_out is not None:
        correction_out.update(P=np.swapaxes(pose.R, 1, 2), target_labels=carry_labels(C, labels, len(Ft)),
                              posed_V=pose.V, pose_residual=pose.residual, seed_frame=pose.seed_frame)
    return pose.V


def transfer(source_frames, source_faces, target_V, target_F, correspondence=None, source_labels=None, *,
             correction: str = "smooth", weights: str = "area", translation: str = "rigid", batch: int = 1,
             progress: Callable[[int, int], None] | None = None, timings: dict | None = None,
             correction_out: dict | None = None) -> np.ndarray:
    """Transfer a source animation onto a target mesh (Sumner & Popović 2004; Lee et al. 2006, Eq. 9).

    Parameters
    ----------
    source_frames : (T, n_s, 3) float64
        ``source_frames[0]`` is the source reference pose; gradients are taken relative to it
        (or to it posed onto the target, ``correction="posed"``).
    source_faces : (m_s, 3) int64
    target_V : (n_t, 3) float64
        Target reference pose.
    target_F : (m_t, 3) int64
    correspondence : (k, 2) int64, optional
        (source_face, target_face) pairs (:mod:`nearrigid.transfer.correspondence`); ``None`` is the
        identity for meshes with the same connectivity.
    source_labels : (m_s,) int64, optional
        A segmentation of the source into near-rigid parts. When given, the target may be in
        another pose than the source's reference (see ``correction``).
    correction : {"posed", "smooth", "parts", "auto"}
        With ``source_labels``: ``"posed"`` poses the source's reference onto the target through
        the source's smooth skin (:func:`nearrigid.transfer.posing.pose_source`) and transfers
        the source's deformations relative to that posed reference; ``"parts"`` turns every face
        of a part by the part's Sec. 5 rotation ``P`` (:func:`part_rotations`, Eq. 9 as written);
        ``"smooth"`` blends those rotations across the part boundaries first
        (:func:`nearrigid.transfer.smooth_rotations.smooth_rotations`); ``"auto"`` is ``"posed"``
        when the posed source lands within ``POSE_AUTO_RESIDUAL`` of the target's diagonal (the
        source's character in another pose), else ``"smooth"`` (a character of other proportions).
    weights : {"uniform", "area"}
        See :class:`DeformationTransfer`.
    translation : {"rigid", "fixed"}
        ``"rigid"``: each frame, the target's vertex centroid follows the best rigid motion of the
        whole source relative to its reference (:func:`rigid_motions`; the posed reference with
        ``"posed"``), so a rigidly moving source gives the same rigid motion of the target.
        ``"fixed"``: the target's centroid stays where it is in the target reference.
    batch : int
        Frames solved together (one multi-column triangular solve). 1 is as fast as any on the
        horse -> camel case (larger right-hand sides fall out of cache) and reports every frame.
    progress : callable, optional
        ``progress(done, total)`` after each batch, i.e. after every frame by default.
    timings : dict, optional
        If given, filled with seconds: ``setup`` (gradients of the source reference, the pose or
        the Sec. 5 rotations), ``factor`` (building and factoring the system) and ``solve`` (all frames).
    correction_out : dict, optional
        With ``source_labels``, filled with ``P`` ``(K, 3, 3)`` (per part, the rotation taking the
        target's orientation to the source reference's: Sec. 5's rotations, or the transposed
        pose rotations), ``target_labels`` ``(m_t,)`` (:func:`carry_labels`) and ``correction``
        (the one used: ``"auto"`` resolved); through the posed source also ``posed_V``,
        ``pose_residual`` and ``seed_frame`` (:class:`nearrigid.transfer.posing.SourcePose`).

    Returns
    -------
    X : (T, n_t, 3) float64
        The target in every source frame, in the target's vertex order. Without ``source_labels``,
        ``X[0]`` is the target reference; with them, ``X[0]`` is the target moved into the source's
        reference pose.

    Notes
    -----
    Through a posed source, the pair ``(s, t)`` asks for ``S_s G_s^{-1}`` with ``G_s`` the posed
    reference's gradient: the source's deformation from the target's pose, not from its own
    reference. For the same character in another pose (the posed source equal to the target)
    this gives back the source's frames exactly.

    Eq. 9 asks for ``P_tj x S_sj`` per face. Take a part whose target reference is the source part
    rotated by ``P^T`` (``P`` maps target normals onto source normals) and a source deformation
    ``S`` of that part. The target must first be turned into the source's orientation, ``P``, and
    then deformed like the source, ``S``: the target gradient is ``S @ P`` in column-vector
    notation. Composing the other way, ``P @ S``, would apply the source's deformation along the
    target's misaligned axes. Eq. 9's ``P x S`` is read as "P, then S", i.e. ``S @ P`` here.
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
    reference, corrections, used = X[0], None, None
    if source_labels is not None and correction in ("posed", "auto"):
        posed = _posed_reference(X, Fs, Vt, Ft, C, source_labels, correction_out, auto=correction == "auto")
        reference, used = (X[0], "smooth") if posed is None else (posed, "posed")
    if source_labels is not None and correction not in ("posed", "auto"):
        used = correction
    if used in ("smooth", "parts"):
        corrections = _sec5_corrections(X[0], Fs, Vt, Ft, C, source_labels, used, correction_out)
    if correction_out is not None and used is not None:
        correction_out["correction"] = used
    Vinv, src_degenerate = reference_frames_inverse(reference, Fs)
    pair_w = None
    if src_degenerate.any():
        log.warning("transfer: %d degenerate source faces are left out", int(src_degenerate.sum()))
        pair_w = (~src_degenerate[C[:, 0]]).astype(np.float64)
    if translation == "rigid":
        R, b = rigid_motions(np.concatenate([reference[None], X]))
        R, b = R[1:], b[1:]
    else:
        R, b = np.broadcast_to(np.eye(3), (len(X), 3, 3)), np.zeros((len(X), 3))
    t_setup = time.perf_counter()
    solver = DeformationTransfer(Vt, Ft, C, n_source_faces=len(Fs), corrections=corrections, weights=weights,
                                 pair_weights=pair_w)
    t_factor = time.perf_counter()
    out = _solve_frames(solver, Vinv, X, Fs, (R, b), max(1, int(batch)), progress)
    if timings is not None:
        timings.update(setup=t_setup - clock, factor=t_factor - t_setup, solve=time.perf_counter() - t_factor)
    return out


def _solve_frames(solver, Vinv, X, Fs, motion, batch, progress) -> np.ndarray:
    """Every frame's gradients relative to the reference ``Vinv``, solved ``batch`` frames at a time."""
    R, b = motion
    T = len(X)
    out = np.empty((T, solver.n_target_vertices, 3))
    for start in range(0, T, batch):
        stop = min(T, start + batch)
        S = np.stack([frame_gradients(Vinv, X[t], Fs) for t in range(start, stop)])
        out[start:stop] = solver.solve(S, motion=(R[start:stop], b[start:stop]))
        if progress is not None:
            progress(stop, T)
    return out
