"""``segment_animation()``: the end-to-end coarse-to-fine segmentation that the CLI, batch and tests call.

Reference pose -> fast-simplification -> coarse animation with one connectivity ->
``nearrigid.segment`` on the coarse mesh -> nearest coarse face for every original face ->
min-cut refinement of the propagated boundaries on the original mesh -> rigid fits and errors.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np

import nearrigid
from nearrigid.paper.clustering import merge_small_parts
from nearrigid.constants import SMALL_PART_FRACTION
from nearrigid.geometry import face_max
from nearrigid.refinement.params import RefineParams

from .animation import Animation
from .params import (FINE_ITERATIONS, METHODS, PARTS_BAND_FACTOR, PARTS_FINE_ITERATIONS,  # noqa: F401 (re-exported)
                     ParameterError, PipelineParams, refine_keywords)

log = logging.getLogger(__name__)

@dataclass(frozen=True, eq=False)
class CoarseToFine:
    """The meshes of one coarse-to-fine run, built once (:func:`coarse_to_fine`) and passed as one record.

    Attributes
    ----------
    X : (T, n, 3) float64
    F : (m, 3) int64
        The original animation (unit frame).
    Xs : (T, ns, 3) float64
    Fs : (ms, 3) int64
        The mesh that is segmented: the coarse one, or ``X, F`` when not simplified.
    graph : DualGraph
        Dual graph of ``(Xs[0], Fs)``, the one every coarse stage uses.
    coarse : CoarseAnimation or None
    coarse_of_face : (m,) int64 or None
        Nearest coarse face of every original face.
    fine_graph : DualGraph or None
    fine_D : (E,) float64 or None
        Dual graph and Eq. 4 of the original mesh.
    coarse_gradients : (T, ms, 3, 3) float64 or None
    coarse_D : (Es,) float64 or None
        The original mesh's deformation pooled onto the coarse one.
    """

    X: np.ndarray
    F: np.ndarray
    Xs: np.ndarray
    Fs: np.ndarray
    graph: object
    coarse: object = None
    coarse_of_face: np.ndarray | None = None
    fine_graph: object = None
    fine_D: np.ndarray | None = None
    coarse_gradients: np.ndarray | None = None
    coarse_D: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class CoarseParts:
    """Parts on the segmented mesh and the search that made them: labels, its ``D``, ``(K, error)`` steps, error scale."""

    labels: np.ndarray
    D: np.ndarray
    history: list = field(default_factory=list)
    scale: float = 1.0


@dataclass(frozen=True, eq=False)
class PipelineResult:
    """Labels on the original faces and everything a report, a viewer or a transfer needs.

    Attributes
    ----------
    labels : (m,) int64
        Part of every original face, ``0..K-1``, in the input's face order.
    feature_faces : tuple of (s_k,) int64
        Original faces covering each part's feature faces.
    pairs : (E, 2) int64
        Dual edges of the original mesh.
    D : (E,) float64
        Eq. 4 on the original mesh (zeros when not computed: ``refine=False`` with simplification).
    face_deformation : (m,) float64
        Largest ``D_ij`` per original face (heat map).
    coarse : CoarseAnimation or None
        The coarse animation the segmentation ran on (None with ``simplify=False`` or small meshes).
    coarse_labels : (mc,) int64 or None
    coarse_of_face : (m,) int64 or None
        Nearest coarse face of every original face.
    segmentation : nearrigid.Segmentation
        The core result on the mesh it ran on.
    rigidity : nearrigid.RigidityError
    R : (K, T, 3, 3) float64
    t : (K, T, 3) float64
        Best rigid motion of every part in every frame (rigid-skinning approximation).
    timings : dict
        Seconds per stage.
    part_history : list of (int, float)
        ``(K, rigidity error)`` along the part-count search (on the mesh it ran on); empty with
        ``method="paper"``.
    max_error_check : pipeline.max_error.MaxErrorCheck or None
        With ``max_error``: the error on the original mesh and the error of one merge fewer.
    """

    labels: np.ndarray
    feature_faces: tuple
    pairs: np.ndarray
    D: np.ndarray
    face_deformation: np.ndarray
    coarse: object
    coarse_labels: np.ndarray | None
    coarse_of_face: np.ndarray | None
    segmentation: nearrigid.Segmentation
    rigidity: nearrigid.RigidityError
    R: np.ndarray
    t: np.ndarray
    timings: dict
    part_history: list = field(default_factory=list)
    max_error_check: object = None

    @property
    def n_parts(self) -> int:
        return int(self.labels.max()) + 1


def segment_animation(anim: Animation, params: PipelineParams | None = None, progress=None) -> PipelineResult:
    """Segment an animation coarse-to-fine.

    Parameters
    ----------
    anim : Animation
    params : PipelineParams, optional
    progress : callable, optional
        ``progress(stage) -> callable(i, n) or None``: called when a stage starts; a returned
        callable receives per-frame progress of that stage.

    Returns
    -------
    PipelineResult
        In the input's units (translations, coarse positions, ``D_ij``).

    Notes
    -----
    The work is done in the unit frame of the reference pose's bounding box
    (:func:`pipeline.units.unit_animation`), so any finite coordinates work, 1e-200 or 1e200
    alike; every stage is scale-invariant, so the labels do not depend on the units.
    """
    from .units import result_in_input_units, unit_animation

    if anim.frames.shape[0] < 2:
        raise nearrigid.InputError(f"{anim.source}: expected at least 2 frames (a reference pose and a deformed one), "
                                   f"got {anim.frames.shape[0]}")
    unit, frame = unit_animation(anim)
    return result_in_input_units(_segment_unit(unit, params or PipelineParams(), progress), frame)


def _segment_unit(anim: Animation, params: PipelineParams, progress) -> PipelineResult:
    """:func:`segment_animation` on an animation already in unit coordinates: context, coarse, fine, fit."""
    X, F = anim.frames, anim.faces
    if params.parts is not None and params.parts > len(F):
        raise nearrigid.UnreachablePartCount(f"{params.parts} parts asked of a mesh of {len(F)} faces; nearest reachable: {len(F)}", len(F))
    timings: dict[str, float] = {}
    stage = _stages(progress, timings)
    ctx = coarse_to_fine(X, F, params, stage)
    seg, parts = _coarse_stage(ctx, params, stage, progress, timings)
    fine = _fine_stage(ctx, seg, parts, params, stage)
    labels, check = fine.labels, None
    if params.max_error is not None:
        from .max_error import hold_max_error

        with stage("holding the error bound", "max_error"):
            labels, parts, check = hold_max_error(ctx, params, parts, labels, fine.carry, fine.pairs)
    labels = nearrigid.validate.compact_labels(labels)
    K = int(labels.max()) + 1
    feature_faces = tuple(fine.features[labels[fine.features] == k] for k in range(K))
    with stage("rigid fits", "rigid_fits") as bar:
        R, trans, rigidity = _fit_stage(X, F, labels, bar)
    log.info("%s: %d parts, rigidity error %.3f", anim.source or "animation", K, rigidity.overall)
    return PipelineResult(
        labels=labels, feature_faces=feature_faces, pairs=fine.pairs, D=fine.D,
        face_deformation=face_max(fine.pairs, fine.D, len(F)), coarse=ctx.coarse,
        coarse_labels=parts.labels if ctx.coarse is not None else None, coarse_of_face=ctx.coarse_of_face,
        segmentation=seg, rigidity=rigidity, R=R, t=trans, timings=timings, part_history=parts.history,
        max_error_check=check,
    )


def _stages(progress, timings: dict):
    """``stage(name, key)``: a context manager that starts progress stage ``name`` and records its seconds as ``key``."""
    import contextlib

    @contextlib.contextmanager
    def stage(name: str, key: str):
        bar = progress(name) if progress is not None else None
        t0 = time.perf_counter()
        yield bar
        timings[key] = time.perf_counter() - t0

    return stage


def coarse_to_fine(X, F, params: PipelineParams, stage) -> CoarseToFine:
    """The :class:`CoarseToFine` record of ``(X, F)``: simplification, nearest coarse faces, pooled ``D`` (built once)."""
    from .coarse import simplify_animation
    from .propagate import nearest_faces

    if not (params.simplify and len(F) > params.target_faces):
        return CoarseToFine(X=X, F=F, Xs=X, Fs=F, graph=nearrigid.dual_graph(X[0], F))
    with stage("simplifying", "simplify") as bar:
        coarse = simplify_animation(X, F, params.target_faces, progress=bar)
    with stage("propagating", "propagate"):
        coarse_of_face = nearest_faces(X[0], F, coarse.frames[0], coarse.faces)
    with stage("fine deformation", "fine_deformation") as bar:
        graph = nearrigid.dual_graph(coarse.frames[0], coarse.faces)
        pooled = nearrigid.pool_deformation(X, F, graph, coarse_of_face, progress=bar)
    return CoarseToFine(X=X, F=F, Xs=coarse.frames, Fs=coarse.faces, graph=graph, coarse=coarse,
                        coarse_of_face=coarse_of_face, fine_graph=pooled.fine_graph, fine_D=pooled.fine_D,
                        coarse_gradients=pooled.coarse_gradients, coarse_D=pooled.coarse_D)


def _coarse_stage(ctx: CoarseToFine, params: PipelineParams, stage, progress, timings: dict):
    """The paper's segmentation of the segmented mesh, then (refined) the rigid refinement and part count there."""
    inner = (lambda name: progress(f"segmenting: {name}")) if progress is not None else None
    with stage("segmenting", "segment"), _blas_threads(len(ctx.Fs)):
        if ctx.coarse is not None:
            seg = nearrigid.segment(ctx.Xs, ctx.Fs, params.segment, progress=inner, gradients=ctx.coarse_gradients,
                                    deformation=ctx.coarse_D, method="paper")
        else:
            seg = nearrigid.segment(ctx.Xs, ctx.Fs, params.segment, progress=inner, method="paper")
    timings.update({f"segment.{k}": v for k, v in seg.timings.items()})
    parts = CoarseParts(labels=seg.labels, D=seg.D)
    if params.method == "refined":
        with stage("rigid refinement", "rigid_refinement") as bar:
            parts = _refine_parts(ctx, seg, params, bar)
    return seg, parts


@dataclass(frozen=True, eq=False)
class FineParts:
    """The fine stage's result: labels on the original mesh, its dual edges and ``D``, feature faces, the stage itself."""

    labels: np.ndarray
    pairs: np.ndarray
    D: np.ndarray
    features: np.ndarray
    carry: Callable  # coarse labels -> labels on the original mesh (what --max-error reruns)


def _fine_stage(ctx: CoarseToFine, seg, parts: CoarseParts, params: PipelineParams, stage) -> FineParts:
    """Coarse labels carried to the original mesh and its boundaries re-cut there (refined, or the paper's Eq. 8)."""
    if ctx.coarse is None:
        return FineParts(parts.labels, seg.pairs, seg.D, np.concatenate(seg.feature_faces), lambda coarse_labels: coarse_labels)
    labels = parts.labels[ctx.coarse_of_face]
    is_feature = np.zeros(len(ctx.Fs), dtype=bool)
    is_feature[np.concatenate(seg.feature_faces)] = True
    features = np.flatnonzero(is_feature[ctx.coarse_of_face])
    graph, D = ctx.fine_graph, ctx.fine_D
    width = params.fine_band * ctx.graph.geod.mean()
    rp = params.refinement

    def carry(coarse_labels):
        return _fine_band(ctx, coarse_labels[ctx.coarse_of_face], width, rp)

    if params.method == "refined":
        with stage("refining boundaries", "refine") as bar:
            wide = params.parts is not None
            labels = _fine_band(ctx, labels, params.parts_band_factor * width if wide else width, rp,
                                PARTS_FINE_ITERATIONS if wide else FINE_ITERATIONS, progress=bar)
    elif params.refine:
        with stage("refining boundaries", "refine"):
            cap = nearrigid.cut_capacities(graph, D, params.segment.alpha)
            labels = nearrigid.smooth_boundaries(graph, labels, cap, width, fixed=features)
    else:
        labels = nearrigid.merge_islands(graph, labels, keep=features)
    if params.method == "paper":
        # The fine cuts can squeeze a coarse part to a few faces (a sliver at a joint): the same
        # size rule as on the coarse mesh hands it to a neighbour.
        labels = merge_small_parts(graph, labels, SMALL_PART_FRACTION * params.segment.stop_area * graph.face_area.sum())
    return FineParts(labels, graph.pairs, D, features, carry)


def _fit_stage(X, F, labels, progress=None):
    """The best rigid motion of every part in every frame and the rigidity error (``labels`` compact).

    ``progress(i, 3)`` after each of the three steps (vertex parts, fits, error).
    """
    tick = progress if progress is not None else (lambda i, n: None)
    vertex_part = nearrigid.vertex_labels(X[0], F, labels)
    tick(1, 3)
    R, trans = nearrigid.fit_rigid_motions(X, vertex_part, int(labels.max()) + 1)
    tick(2, 3)
    # labels are compact here, so the fits above are the ones rigidity_error would redo.
    rigidity = nearrigid.rigidity_error(X, F, labels, vertex_part=vertex_part, motions=(R, trans))
    tick(3, 3)
    return R, trans, rigidity


def _boundary_band(graph, labels, width: float) -> np.ndarray:
    """Faces within ``width`` (centroid paths) of a part boundary."""
    from scipy.sparse.csgraph import dijkstra

    cross = labels[graph.pairs[:, 0]] != labels[graph.pairs[:, 1]]
    seeds = np.unique(graph.pairs[cross])
    if seeds.size == 0:
        return np.zeros(graph.n_faces, dtype=bool)
    # The matrix holds both directions of every dual edge: directed=True, without scipy's transpose.
    return np.isfinite(dijkstra(graph.matrix(graph.geod), directed=True, indices=seeds, min_only=True, limit=width))


#: Meshes (and bands) of at most this many faces are segmented (refined) with one BLAS thread:
#: see :func:`_blas_threads`.
ONE_BLAS_THREAD_FACES = 100_000


def _blas_threads(n_faces: int):
    """One BLAS thread for the work on ``n_faces`` faces if that is at most :data:`ONE_BLAS_THREAD_FACES`.

    The products there (landmark rows, a band's vertex moments times a few dozen parts) take
    milliseconds, less than a second BLAS thread's wake-up and busy wait after each; on a shared
    machine that busy wait takes the CPU the work needs. Measured on horse-gallop: the paper's
    segmentation of the 3,000-face coarse mesh 0.73 s CPU with one thread against 0.90 s with
    two, the band on the original mesh (5.7k faces) 0.12 s against 0.19 s; the labels are the
    same. (``split_merge`` limits itself the same way.) Larger meshes keep the threads.
    """
    import contextlib

    if n_faces > ONE_BLAS_THREAD_FACES:
        return contextlib.nullcontext()
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


def _fine_band(ctx: CoarseToFine, labels, width: float, rp: RefineParams, iterations: int = FINE_ITERATIONS,
               progress=None) -> np.ndarray:
    """The refinement in a band of ``width`` around the propagated boundaries of the original mesh (``progress`` as :func:`nearrigid.refine`'s)."""
    graph = ctx.fine_graph
    labels = nearrigid.merge_islands(graph, labels)
    band = _boundary_band(graph, labels, width)
    with _blas_threads(int(np.count_nonzero(band))):
        return nearrigid.refine(ctx.X, ctx.F, labels, D=ctx.fine_D, graph=graph, active=band, progress=progress,
                                **refine_keywords(rp, max_iterations=iterations)).labels


def _refine_parts(ctx: CoarseToFine, seg, params: PipelineParams, progress=None) -> CoarseParts:
    """The rigid-fit refinement and the part count on the mesh that was segmented.

    ``max_error`` is the report's figure on the original mesh; the search runs on the coarse one,
    so the threshold is carried over by the ratio of the two errors of the starting parts (and
    :func:`pipeline.max_error.hold_max_error` checks it on the original mesh afterwards). With
    ``parts``, a fixed-K swap on the coarse mesh is kept if the original mesh's error of its
    labels (carried over, made connected) falls, and the swaps' data term weighs every coarse
    face by the original vertices it stands for (what that error counts): the coarse mesh's
    error alone let a swap raise the original's (horse-gallop at K = 20: 3.27 -> 3.29).
    """
    X, F, Xs, Fs = ctx.X, ctx.F, ctx.Xs, ctx.Fs
    scale, cap = 1.0, None
    if params.max_error is not None:
        from .max_error import error_scale, max_parts

        scale, cap = error_scale(X, F, Xs, Fs, seg.labels, ctx.coarse_of_face), max_parts(len(Fs))
    score = weight = None
    if params.parts is not None and ctx.coarse is not None:
        from nearrigid.refinement.carried_error import carried_error

        score = carried_error(X, F, ctx.fine_graph, ctx.coarse_of_face, len(Fs))
        weight = score.face_weight
    result = nearrigid.split_merge(Xs, Fs, seg.labels, parts=params.parts, max_error=params.max_error, D=seg.D,
                                   graph=ctx.graph, error_scale=scale, max_parts=cap, score=score, swap_weight=weight,
                                   progress=progress, **refine_keywords(params.refinement))
    return CoarseParts(labels=result.labels, D=seg.D, history=list(result.history), scale=scale)
