"""``--max-error E``: the fewest parts whose rigidity error on the original mesh is at most ``E``.

The part-count search runs on the coarse mesh (:func:`nearrigid.split_merge`), whose rigidity
error is not the report's: the original mesh has other vertices, and the band refinement on it
moves the boundaries again. :func:`hold_max_error` measures the report's figure after the fine
stage and, while it exceeds ``E``, searches the coarse mesh again from its last parts with the
measured original / coarse error ratio (``MAX_ERROR_ROUNDS`` rounds), then one more part at a
time. Once within ``E`` it merges, on the original mesh, any two adjacent parts whose union
stays within ``E`` (:func:`nearrigid.refinement.merge_errors.merge_errors`), so that the result is
guaranteed: error at most ``E``, and no merge of two adjacent parts stays within ``E``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np

import nearrigid
from nearrigid.validate import compact_labels
from nearrigid.constants import MAX_ERROR_FACES_PER_PART, MAX_ERROR_PARTS, MAX_ERROR_ROUNDS

log = logging.getLogger(__name__)

class UnreachableMaxError(nearrigid.InputError):
    """No part count up to the search's limit reaches the asked error; ``nearest`` is the lowest found."""

    def __init__(self, message: str, nearest: float):
        super().__init__(message)
        self.nearest = float(nearest)


@dataclass(frozen=True)
class MaxErrorCheck:
    """What :func:`hold_max_error` measured on the original mesh (``report.json``'s ``part_count.max_error``).

    Attributes
    ----------
    max_error : float
        The bound asked for.
    error : float
        Rigidity error of the result on the original mesh (the report's ``rigidity_error``).
    parts : int
    searches : int
        Coarse searches run (1: the first one held).
    error_scale : float
        Original / coarse error ratio the last coarse search used.
    merged : int
        Parts merged on the original mesh after the searches.
    fewer_parts_error : float or None
        Lowest rigidity error of ``parts - 1`` parts made by merging two adjacent parts (above
        ``max_error``); None when no two parts are adjacent.
    """

    max_error: float
    error: float
    parts: int
    searches: int
    error_scale: float
    merged: int
    fewer_parts_error: float | None

    def to_dict(self) -> dict:
        return asdict(self)


def max_parts(n_coarse_faces: int) -> int:
    """Most parts the search makes on a coarse mesh of ``n_coarse_faces`` faces."""
    return max(1, min(MAX_ERROR_PARTS, n_coarse_faces // MAX_ERROR_FACES_PER_PART))


def error_scale(X, F, Xs, Fs, coarse_labels, coarse_of_face) -> float:
    """Original / coarse rigidity error of the same parts (``coarse_of_face=None``: one mesh, 1)."""
    if coarse_of_face is None:
        return 1.0
    fine = nearrigid.rigidity_error(X, F, compact_labels(coarse_labels[coarse_of_face])).overall
    here = nearrigid.rigidity_error(Xs, Fs, coarse_labels).overall
    return fine / here if here > 0 else 1.0


def _round_up(x: float) -> float:
    """``x`` rounded up to 3 significant digits: asking for the printed figure then succeeds."""
    if not x > 0:
        return 0.0
    q = 10.0 ** (math.floor(math.log10(x)) - 2)
    return math.ceil(x / q - 1e-9) * q


def hold_max_error(ctx, params, parts, labels, fine: Callable, pairs) -> tuple:
    """Labels on the original mesh with rigidity error at most ``params.max_error`` and no merge that stays within it.

    Parameters
    ----------
    ctx : pipeline.run.CoarseToFine
        The original mesh ``X, F``, the mesh the part count was searched on ``Xs, Fs`` (the
        coarse one, or the original) and its dual graph.
    params : pipeline.params.PipelineParams
        ``max_error`` and the refinement parameters the searches use.
    parts : pipeline.run.CoarseParts
        The search's result: coarse labels, their ``D_ij``, the ``(K, error)`` steps, the
        original / coarse error ratio it used.
    labels : (m,) int64
        ``fine(parts.labels)``: the parts on the original mesh.
    fine : callable
        ``fine(coarse_labels) -> (m,) int64``: the fine stage (propagation and band refinement).
    pairs : (E, 2) int64
        Dual edges of the original mesh (part adjacency).

    Returns
    -------
    labels : (m,) int64
    parts : pipeline.run.CoarseParts
        The last search's, its history extended.
    check : MaxErrorCheck

    Raises
    ------
    UnreachableMaxError
        Even ``max_parts(ms)`` parts stay above ``max_error``.

    Notes
    -----
    The error is :func:`nearrigid.rigidity_error` (Kavan et al. 2010), the report's figure.
    Each further search tightens the coarse bound strictly: with ``E_c`` the coarse error that
    met ``E / s`` and ``e > E`` the original one, the measured ratio ``e / E_c > s``.
    """
    import dataclasses

    from .params import refine_keywords

    X, F, Xs, Fs = ctx.X, ctx.F, ctx.Xs, ctx.Fs
    E = float(params.max_error)
    options = dict(D=parts.D, graph=ctx.graph, **refine_keywords(params.refinement))
    coarse_labels, scale, history = parts.labels, parts.scale, list(parts.history)
    cap = max_parts(len(Fs))

    def measure(lab):
        lab = compact_labels(lab)
        return lab, nearrigid.rigidity_error(X, F, lab).overall

    labels, err = measure(labels)
    best = (err, labels, coarse_labels)
    searches = 1
    while err > E and searches <= MAX_ERROR_ROUNDS + cap and int(coarse_labels.max()) + 1 < cap:
        K = int(coarse_labels.max()) + 1
        if searches <= MAX_ERROR_ROUNDS:
            here = nearrigid.rigidity_error(Xs, Fs, coarse_labels).overall
            scale = max(err / here if here > 0 else scale, scale * err / E if E > 0 else scale)
            res = nearrigid.split_merge(Xs, Fs, coarse_labels, max_error=E, error_scale=scale, max_parts=cap, **options)
        elif K < cap:  # the ratio keeps moving: one more part at a time
            res = nearrigid.split_merge(Xs, Fs, coarse_labels, parts=K + 1, **options)
        else:
            break
        searches += 1
        history += res.history
        coarse_labels = res.labels
        labels, err = measure(fine(coarse_labels))
        log.info("max error %g: search %d, error scale %.3f -> %d parts, error %.3f on the original mesh", E, searches, scale,
                 int(labels.max()) + 1, err)
        if err < best[0]:
            best = (err, labels, coarse_labels)
    if err > E:
        err, labels, _ = best
        nearest = _round_up(err)
        raise UnreachableMaxError(f"{E:g} cannot be reached with up to {cap} parts: the lowest rigidity error found is "
                                  f"{err:.4g} ({int(labels.max()) + 1} parts); nearest reachable: {nearest:g}", nearest)

    labels, err, merged, fewer = _merge_within(X, F, labels, err, E, pairs)
    check = MaxErrorCheck(max_error=E, error=float(err), parts=int(labels.max()) + 1, searches=searches, error_scale=float(scale),
                          merged=merged, fewer_parts_error=fewer)
    return labels, dataclasses.replace(parts, labels=coarse_labels, history=history, scale=scale), check


def _adjacent(labels, pairs) -> np.ndarray:
    """``(P, 2)`` pairs of parts ``a < b`` that share a dual edge."""
    li, lj = labels[pairs[:, 0]], labels[pairs[:, 1]]
    cross = li != lj
    return np.unique(np.sort(np.stack([li[cross], lj[cross]], axis=1), axis=1), axis=0).reshape(-1, 2)


def _merge(labels, adjacent, a: int, b: int):
    """Part ``b`` into ``a``, the last part renumbered ``b`` (labels stay ``0..K-2``), in labels and pairs."""
    last = int(labels.max())
    out = np.where(labels == b, a, labels)
    out[out == last] = b
    adj = np.where(adjacent == b, a, adjacent)
    adj = np.where(adj == last, b, adj)
    return out, adj


def _merge_within(X, F, labels, err, E, pairs):
    """Merge adjacent parts on the original mesh, cheapest first, while the error stays within ``E``.

    Returns the labels, their error, the merges made and the lowest error of one more merge.

    Notes
    -----
    All pairs are estimated once (:func:`nearrigid.refinement.merge_errors.merge_errors`); a merge changes
    the summed squared residual by the same amount whatever else was merged, so after merging
    ``(a, b)`` only the pairs with ``a`` or ``b`` are fitted again, the others shifted by the new
    total. The result is measured exactly at the end, and merges are undone while it exceeds
    ``E`` (possible only where three parts meet at a vertex, see ``merge_errors``).
    """
    start = labels = np.asarray(labels, dtype=np.int64)
    adjacent = _adjacent(labels, pairs)
    if len(adjacent) == 0:
        return labels, err, 0, None
    estimate, current = nearrigid.merge_errors(X, F, labels, adjacent)
    done = []
    while len(adjacent):
        p = int(np.argmin(estimate))
        if estimate[p] > E:
            break
        a, b = (int(v) for v in adjacent[p])
        touch = np.any((adjacent == a) | (adjacent == b), axis=1)
        labels, renamed = _merge(labels, adjacent, a, b)
        done.append((a, b))
        redo = np.unique(np.sort(renamed[touch], axis=1), axis=0)
        redo = redo[redo[:, 0] != redo[:, 1]]
        fresh, now = nearrigid.merge_errors(X, F, labels, redo)
        shifted = np.sqrt(np.maximum(estimate[~touch] ** 2 + now ** 2 - current ** 2, 0.0))
        adjacent = np.concatenate([renamed[~touch], redo])
        estimate, current = np.concatenate([shifted, fresh]), now
    while done:
        e = nearrigid.rigidity_error(X, F, labels).overall
        if e <= E:
            err = e
            break
        done.pop()  # a vertex where three parts meet changed hands: step back one merge
        labels, adjacent = start, _adjacent(start, pairs)
        for a, b in done:
            labels, adjacent = _merge(labels, adjacent, a, b)
        estimate = nearrigid.merge_errors(X, F, labels, adjacent)[0]
    fewer = None
    if len(adjacent):
        a, b = adjacent[int(np.argmin(estimate))]
        fewer = float(nearrigid.rigidity_error(X, F, _merge(labels, adjacent, int(a), int(b))[0]).overall)
    return labels, err, len(done), fewer
