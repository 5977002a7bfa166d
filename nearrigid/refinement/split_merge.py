"""Part counts on the refinement's energy: split the part whose split lowers it most, merge the pair that raises it least.

Three modes, one function each over the same :class:`_Search`: exactly ``K`` parts
(:func:`_exact_parts`), the fewest within a rigidity error (:func:`_within_error`) and the
default, a split or merge only if it changes ``E`` by more or less than a part cost
(:func:`_by_part_cost`); the moves are :mod:`.moves`'.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from dataclasses import dataclass, field

import numpy as np

from .. import validate as _validate
from ..constants import PART_SWAP_TRIALS, SPLIT_MERGE_STEP_ITERATIONS, SPLIT_OVERSHOOT
from ..paper.dual_graph import DualGraph, dual_graph
from ..rigidity import vertex_shares
from .energy import RigidEnergy
from .expansion import _among
from .moves import Move, best_split, merge_costs, merge_move, search_error, split_move
from .params import RefineParams, as_refine_params
from .part_swap import part_swap
from .refine import refine, refined_labels
from .search_energy import SearchEnergy

log = logging.getLogger(__name__)


class UnreachablePartCount(_validate.InputError):
    """The asked part count cannot be made of connected parts; ``nearest`` is the closest that can."""

    def __init__(self, message: str, nearest: int):
        super().__init__(message)
        self.nearest = int(nearest)


@dataclass(frozen=True)
class PartCount:
    """Result of :func:`split_merge`.

    Attributes
    ----------
    labels : (m,) int64
        ``0..K-1``, every part one connected patch.
    history : list of (int, float)
        ``(K, rigidity error)`` after every step, the start first (Kavan et al. form, per mille of
        the bounding-box diagonal, :func:`nearrigid.rigidity_error`).
    energy : float
        Refinement energy of ``labels``.
    """

    labels: np.ndarray
    history: list
    energy: float

    @property
    def n_parts(self) -> int:
        return int(self.labels.max()) + 1


def _swap_energy(en: RigidEnergy, D, weight, p: RefineParams) -> SearchEnergy:
    """``en`` with every face's data weighed by ``weight`` (default its share of the vertices), scaled to the same total."""
    w = vertex_shares(en.F, en.X.shape[1]) if weight is None else np.asarray(weight, dtype=np.float64)
    if w.shape != (len(en.F),) or not np.all(np.isfinite(w)) or w.min() < 0 or w.sum() <= 0:
        raise _validate.InputError(f"swap_weight: expected ({len(en.F)},) non-negative finite weights, not all zero")
    graph = dataclasses.replace(en.graph, face_area=w * (en.total_area / w.sum()))
    # The same frames: the vertex moments are en's, only the faces' weights differ.
    tables = en.tables
    return SearchEnergy(en.X, en.F, graph, D, p.lam, p.deformation_weight, vertex_table=None if tables is None else tables.vertex)


def _one_blas_thread(search):
    """Run ``search`` with one BLAS thread, the caller's count restored on return.

    Every product in the search is small (a coarse mesh's moment table times K columns): a second
    BLAS thread saves little on a quiet machine and, on a loaded one, its busy-wait after every
    call takes the CPU the search needs (half the search's wall time on a shared 2-core machine).
    """

    @functools.wraps(search)
    def run(*args, **kwargs):
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="blas"):
            return search(*args, **kwargs)

    return run


@dataclass(eq=False)
class _Search:
    """One search's mesh, energy and parameters, and where it stands: labels, part count, history."""

    X: np.ndarray
    F: np.ndarray
    graph: DualGraph
    D: np.ndarray
    en: RigidEnergy
    params: RefineParams
    n_comp: int
    L: np.ndarray = None
    K: int = 0
    history: list = field(default_factory=list)
    split_cache: dict = field(default_factory=dict)
    progress: object = None  # progress(moves, total) after every move, or None
    moves: int = 0
    total: int = 0

    def tick(self, moves: int = 1) -> None:
        self.moves += moves
        if self.progress is not None:
            self.progress(min(self.moves, self.total), self.total)

    def settle(self, lab, iterations: int = SPLIT_MERGE_STEP_ITERATIONS, changed=None, energy=None) -> np.ndarray:
        """A short refinement of ``lab``; with ``changed``, of those parts and their neighbours only (the rest is settled)."""
        active = None
        if changed is not None:
            li, lj = lab[self.graph.pairs[:, 0]], lab[self.graph.pairs[:, 1]]
            changed = np.asarray(changed, dtype=np.int64)
            touch = _among(li, changed) | _among(lj, changed)
            active = _among(lab, np.concatenate([changed, li[touch], lj[touch]]))
        return refined_labels(self.X, self.F, lab, D=self.D, graph=self.graph, energy=self.en if energy is None else energy,
                              refine_params=self.params, max_iterations=iterations, active=active)

    def error(self, labels) -> float:
        return search_error(self.en, labels)

    def start(self, labels) -> None:
        self.L = self.settle(labels, self.params.max_iterations)
        self.K = int(self.L.max()) + 1
        self.history.append((self.K, self.error(self.L)))

    def accept(self, move: Move) -> None:
        self.L = self.settle(move.labels, changed=move.changed)
        self.K = int(self.L.max()) + 1
        self.history.append((self.K, self.error(self.L)))
        self.tick()

    def split(self, floor: float = -np.inf) -> Move | None:
        return split_move(self.en, self.L, self.K, self.split_cache, floor)

    def merge(self) -> Move | None:
        return merge_move(self.en, self.L, self.K)


def _check_reachable(parts: int, n_comp: int, n_faces: int) -> None:
    if parts < n_comp:
        raise UnreachablePartCount(f"{parts} connected parts cannot be made: the mesh has {n_comp} separate components; nearest reachable: {n_comp}", n_comp)
    if parts > n_faces:
        raise UnreachablePartCount(f"{parts} connected parts cannot be made of the {n_faces} faces segmented; nearest reachable: {n_faces}", n_faces)


def _exact_parts(s: _Search, parts: int, score, swap_weight) -> None:
    """Exactly ``parts``: over-split by ``SPLIT_OVERSHOOT``, merge down, then fixed-K swaps.

    The merges then choose among more cuts than the start had (merging down alone keeps the
    start's cuts, wherever they landed); a start already ``SPLIT_OVERSHOOT`` above ``parts`` has
    them, and is merged down as it is. At K, moves that split one part and merge two others
    reach what one-way steps cannot, their data term counting vertices as the error that scores
    them does.
    """
    extra = int(np.ceil(SPLIT_OVERSHOOT * parts))
    over = s.K if s.K >= parts + extra else max(parts, s.K) + extra
    s.total = (over - s.K) + (over - parts) + PART_SWAP_TRIALS
    while s.K < over:
        move = s.split()
        if move is None:
            if s.K < parts:
                raise UnreachablePartCount(f"{parts} connected parts cannot be made: none of {s.K} parts splits into two connected patches; nearest reachable: {s.K}", s.K)
            break
        s.accept(move)
    while s.K > parts:
        s.accept(s.merge())
    ew = _swap_energy(s.en, s.D, swap_weight, s.params)
    swapped = part_swap(ew, s.L, lambda lab, k, cache: best_split(ew, lab, k, cache), lambda lab, k: merge_costs(ew, lab, k),
                        lambda lab, changed: s.settle(lab, 1, changed=changed, energy=ew),
                        score=score if score is not None else s.error, progress=lambda i, n: s.tick())
    if swapped.swaps:
        s.L = swapped.labels
        s.history.append((s.K, s.error(s.L)))


def _within_error(s: _Search, max_error: float, error_scale: float, max_parts: int | None) -> None:
    """The fewest parts within ``max_error``: split while above it (up to ``max_parts``), then merge while within."""
    while error_scale * s.history[-1][1] > max_error and (max_parts is None or s.K < max_parts):
        move = s.split()
        if move is None:
            break
        s.accept(move)
    while s.K > s.n_comp:
        move = s.merge()
        if move is None:
            break
        trial = s.settle(move.labels, changed=move.changed)
        err = s.error(trial)
        if error_scale * err > max_error:
            break
        s.L, s.K = trial, int(trial.max()) + 1
        s.history.append((s.K, err))


def _by_part_cost(s: _Search, part_cost: float) -> None:
    """The default: merge while a merge costs less than ``part_cost``, else split while a split gains more."""
    for _ in range(2 * s.K):
        move = s.merge()
        if move is not None and -move.gain < part_cost and s.K > s.n_comp:
            s.accept(move)
            continue
        move = s.split(part_cost)
        if move is not None and move.gain > part_cost:
            s.accept(move)
            continue
        break


@_one_blas_thread
def split_merge(frames, faces, labels, *, parts: int | None = None, max_error: float | None = None, D=None,
                graph: DualGraph | None = None, energy: RigidEnergy | None = None, error_scale: float = 1.0,
                max_parts: int | None = None, score=None, swap_weight=None, refine_params: RefineParams | None = None,
                progress=None, **overrides) -> PartCount:
    """Change the number of parts by splits and merges on the refinement energy, refining after each.

    Parameters
    ----------
    frames : (T, n, 3) float64
    faces : (m, 3) int64
    labels : (m,) int64
        Starting parts (e.g. :func:`nearrigid.segment`'s with ``method="paper"``), refined first.
    parts : int, optional
        Exactly this many connected parts.
    max_error : float, optional
        The fewest parts whose rigidity error is at most this (per mille of the diagonal).
    D, graph, energy
        As in :func:`nearrigid.refinement.refine.refine`.
    error_scale : float
        ``max_error`` is compared with ``error_scale`` times the error here (a coarse mesh's
        error against the original's).
    max_parts : int, optional
        With ``max_error``: split no further than this many parts (the error may then stay
        above ``max_error``; the history shows it).
    score : callable, optional
        With ``parts``: ``score(labels) -> float``; a fixed-K swap (:func:`nearrigid.part_swap`)
        is kept if it lowers this, whatever ``E`` does (default: the rigidity error on
        this mesh; a coarse mesh's caller can give the original mesh's,
        :func:`nearrigid.propagated_error`).
    swap_weight : (m,) float64, optional
        With ``parts``: what each face weighs in the swaps' data term instead of its area
        (default: its share of this mesh's vertices, which the rigidity error counts; a coarse
        mesh's caller can give the original mesh's vertices per coarse face).
    progress : callable, optional
        With ``parts``: ``progress(moves, total)`` after every split, merge and fixed-K swap
        evaluated, ``total`` the most the search makes (it may end sooner: the last call is
        ``progress(total, total)``).
    refine_params : RefineParams, optional
        The refinement's parameters (passed on to :func:`nearrigid.refinement.refine.refine`) and
        ``part_cost``: without ``parts`` or ``max_error``, a split is made if it lowers the energy
        by more than this, a merge if it raises it by less (both dimensionless, tessellation
        independent).
    **overrides
        Any :class:`RefineParams` field, e.g. ``split_merge(X, F, L, lam=1.0, part_cost=0.2)``.

    Returns
    -------
    PartCount

    Raises
    ------
    UnreachablePartCount
        ``parts`` below the mesh's number of components, above its number of faces, or not
        reached because no part can be split into two connected patches.

    Notes
    -----
    A split fits two rigid motions inside a part (started from halves across its principal axis)
    and alternates fits with a binary graph cut of the same energy; the part among the
    ``SPLIT_CANDIDATES`` with the largest data term whose split lowers ``E`` most is split. A
    merge's cost comes from the union's rigid fit (weighted moments, no per-vertex work). Every
    step is followed by a short :func:`nearrigid.refinement.refine.refine`; with ``parts``, once K is
    reached, :func:`nearrigid.part_swap` moves cuts at that K; the result gets a full refinement.
    """
    p = as_refine_params(refine_params, **overrides)
    X, F = _validate.as_mesh_animation(frames, faces)
    L = _validate.as_labels(labels, len(F)).copy()
    graph = dual_graph(X[0], F) if graph is None else graph
    D = np.zeros(graph.n_edges) if D is None else np.asarray(D, dtype=np.float64)
    en = SearchEnergy(X, F, graph, D, p.lam, p.deformation_weight) if energy is None else energy
    n_comp, _ = graph.components()
    if parts is not None:
        _check_reachable(parts, n_comp, len(F))
    s = _Search(X=X, F=F, graph=graph, D=D, en=en, params=p, n_comp=n_comp, progress=progress if parts is not None else None)
    s.start(L)
    if parts is not None:
        _exact_parts(s, parts, score, swap_weight)
    elif max_error is not None:
        _within_error(s, max_error, error_scale, max_parts)
    else:
        _by_part_cost(s, p.part_cost)
    if s.progress is not None and s.moves < s.total:
        s.progress(s.total, s.total)  # the search ended before its bound: end the count
    L, history = s.L, s.history
    r = refine(X, F, L, D=D, graph=graph, energy=en, refine_params=p) if len(history) > 1 else None
    if r is None:
        return PartCount(labels=L, history=history, energy=en.energy(L))
    L = r.labels
    if history[-1][0] != int(L.max()) + 1 or r.moves:
        history.append((int(L.max()) + 1, search_error(en, L)))
    log.info("part count: %s", ", ".join(f"K={k} {e:.3f}" for k, e in history))
    return PartCount(labels=L, history=history, energy=float(r.energy[-1]))
