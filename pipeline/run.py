"""``segment_animation()``: the end-to-end coarse-to-fine segmentation that the CLI, batch and tests call.

Reference pose -> fast-simplification -> coarse animation with one connectivity ->
``nearrigid.segment`` on the coarse mesh -> nearest coarse face for every original face ->
min-cut refinement of the propagated boundaries on the original mesh -> rigid fits and errors.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field

import numpy as np

import nearrigid
from nearrigid import SegmentParams
from nearrigid.paper.clustering import merge_small_parts
from nearrigid.constants import SMALL_PART_FRACTION

from .animation import Animation

log = logging.getLogger(__name__)

#: ``PipelineParams.method`` values (``--method``).
METHODS = ("refined", "paper")


@dataclass(frozen=True)
class PipelineParams:
    """Everything that decides a result (the report serialises it; batch hashes it).

    Attributes
    ----------
    target_faces : int
        Coarse face count for the segmentation; meshes at or below it are segmented as they are.
    simplify : bool
        False segments the original mesh directly (slow on large meshes: the paper's setting).
    refine : bool
        Re-cut the propagated boundaries on the original mesh (Sec. 3.4 with fine ``D_ij``).
    fine_band : float
        Half-width of the fine refinement band in coarse mean dual-edge lengths.
    segment : SegmentParams
        The paper's parameters for the coarse segmentation.
    method : {"refined", "paper"}
        ``"refined"``: the paper's segmentation, then the global rigid-fit refinement and part
        count (:func:`nearrigid.refinement.refine.refine`, :func:`nearrigid.refinement.split_merge.split_merge`) on
        the coarse mesh and in a band around the boundaries on the original one; ``"paper"``:
        the paper's steps only.
    parts : int or None
        Exactly this many connected parts (``method="refined"``).
    max_error : float or None
        The fewest parts whose rigidity error is at most this (``method="refined"``).
    """

    target_faces: int = 3000
    simplify: bool = True
    refine: bool = True
    fine_band: float = 1.5
    segment: SegmentParams = field(default_factory=SegmentParams)
    method: str = "refined"
    parts: int | None = None
    max_error: float | None = None

    def __post_init__(self):
        if self.method not in METHODS:
            raise nearrigid.InputError(f"method: expected one of {', '.join(METHODS)}, got {self.method!r}")
        if self.parts is not None and self.max_error is not None:
            raise nearrigid.InputError("parts and max_error: give one of them, not both")
        if self.parts is not None and self.parts < 1:
            raise nearrigid.InputError(f"parts: expected a positive number of parts, got {self.parts}")
        if self.max_error is not None and not (self.max_error >= 0 and np.isfinite(self.max_error)):
            raise nearrigid.InputError(f"max_error: expected a finite non-negative rigidity error, got {self.max_error}")
        if (self.parts is not None or self.max_error is not None) and self.method != "refined":
            raise nearrigid.InputError("parts and max_error need method 'refined'")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["segment"] = self.segment.to_dict()
        return d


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


def _face_max(pairs, D, m):
    out = np.zeros(m)
    np.maximum.at(out, pairs[:, 0], D)
    np.maximum.at(out, pairs[:, 1], D)
    return out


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
    """:func:`segment_animation` on an animation already in unit coordinates."""
    from .coarse import simplify_animation
    from .propagate import nearest_faces

    X, F = anim.frames, anim.faces
    if params.parts is not None and params.parts > len(F):
        raise nearrigid.UnreachablePartCount(f"{params.parts} parts asked of a mesh of {len(F)} faces; nearest reachable: {len(F)}", len(F))
    timings: dict[str, float] = {}

    def stage(name):
        bar = progress(name) if progress is not None else None
        return bar, time.perf_counter()

    coarse = None
    if params.simplify and len(F) > params.target_faces:
        bar, t0 = stage("simplifying")
        coarse = simplify_animation(X, F, params.target_faces, progress=bar)
        timings["simplify"] = time.perf_counter() - t0
    Xs, Fs = (coarse.frames, coarse.faces) if coarse is not None else (X, F)

    coarse_of_face = None
    pooled = None
    if coarse is not None:
        bar, t0 = stage("propagating")
        coarse_of_face = nearest_faces(X[0], F, coarse.frames[0], coarse.faces)
        timings["propagate"] = time.perf_counter() - t0
        bar, t0 = stage("fine deformation")
        coarse_graph = nearrigid.dual_graph(coarse.frames[0], coarse.faces)
        pooled = nearrigid.pool_deformation(X, F, coarse_graph, coarse_of_face, progress=bar)
        timings["fine_deformation"] = time.perf_counter() - t0

    bar, t0 = stage("segmenting")
    inner = (lambda name: progress(f"segmenting: {name}")) if progress is not None else None
    with _blas_threads(len(Fs)):
        if pooled is not None:
            seg = nearrigid.segment(Xs, Fs, params.segment, progress=inner, gradients=pooled.coarse_gradients,
                                    deformation=pooled.coarse_D, method="paper")
        else:
            seg = nearrigid.segment(Xs, Fs, params.segment, progress=inner, method="paper")
    timings["segment"] = time.perf_counter() - t0
    timings.update({f"segment.{k}": v for k, v in seg.timings.items()})

    seg_labels = seg.labels
    history = []
    scale = 1.0
    if params.method == "refined":
        bar, t0 = stage("rigid refinement")
        seg_labels, history, scale = _refine_parts(X, F, Xs, Fs, seg, params, coarse_of_face,
                                                   pooled.fine_graph if pooled is not None else None)
        timings["rigid_refinement"] = time.perf_counter() - t0

    if coarse is not None:
        labels = seg_labels[coarse_of_face]
        is_feature = np.zeros(len(coarse.faces), dtype=bool)
        is_feature[np.concatenate(seg.feature_faces)] = True
        fine_features = np.flatnonzero(is_feature[coarse_of_face])
        graph, D = pooled.fine_graph, pooled.fine_D
        width = params.fine_band * coarse_graph.geod.mean()

        def fine(coarse_labels):
            return _fine_band(X, F, coarse_labels[coarse_of_face], graph, D, width)

        if params.method == "refined":
            bar, t0 = stage("refining boundaries")
            wide = params.parts is not None
            labels = _fine_band(X, F, labels, graph, D, PARTS_BAND_FACTOR * width if wide else width,
                                PARTS_FINE_ITERATIONS if wide else FINE_ITERATIONS)
            timings["refine"] = time.perf_counter() - t0
        elif params.refine:
            bar, t0 = stage("refining boundaries")
            cap = nearrigid.cut_capacities(graph, D, params.segment.alpha)
            labels = nearrigid.smooth_boundaries(graph, labels, cap, params.fine_band * coarse_graph.geod.mean(), fixed=fine_features)
            timings["refine"] = time.perf_counter() - t0
        else:
            labels = nearrigid.merge_islands(graph, labels, keep=fine_features)
        if params.method == "paper":
            # The fine cuts can squeeze a coarse part to a few faces (a sliver at a joint): the same
            # size rule as on the coarse mesh hands it to a neighbour.
            labels = merge_small_parts(graph, labels, SMALL_PART_FRACTION * params.segment.stop_area * graph.face_area.sum())
        pairs = graph.pairs
    else:
        labels, pairs, D = seg_labels, seg.pairs, seg.D
        fine_features = np.concatenate(seg.feature_faces)

        def fine(coarse_labels):
            return coarse_labels

    check = None
    if params.max_error is not None:
        from .max_error import hold_max_error

        bar, t0 = stage("holding the error bound")
        labels, seg_labels, history, check = hold_max_error(
            X, F, Xs, Fs, nearrigid.dual_graph(Xs[0], Fs), seg.D, seg_labels, labels, fine, max_error=params.max_error,
            scale=scale, history=history, pairs=pairs)
        timings["max_error"] = time.perf_counter() - t0
    labels = nearrigid.validate.compact_labels(labels)
    K = int(labels.max()) + 1
    feature_faces = tuple(fine_features[labels[fine_features] == k] for k in range(K))

    bar, t0 = stage("rigid fits")
    vertex_part = nearrigid.vertex_labels(X[0], F, labels)
    R, trans = nearrigid.fit_rigid_motions(X, vertex_part, int(labels.max()) + 1)
    # labels are compact here, so the fits above are the ones rigidity_error would redo.
    rigidity = nearrigid.rigidity_error(X, F, labels, vertex_part=vertex_part, motions=(R, trans))
    timings["rigid_fits"] = time.perf_counter() - t0
    log.info("%s: %d parts, rigidity error %.3f", anim.source or "animation", int(labels.max()) + 1, rigidity.overall)
    return PipelineResult(
        labels=labels,
        feature_faces=feature_faces,
        pairs=pairs,
        D=D,
        face_deformation=_face_max(pairs, D, len(F)),
        coarse=coarse,
        coarse_labels=seg_labels if coarse is not None else None,
        coarse_of_face=coarse_of_face,
        segmentation=seg,
        rigidity=rigidity,
        R=R,
        t=trans,
        timings=timings,
        part_history=history,
        max_error_check=check,
    )


#: Refinement rounds on the original mesh's band (the coarse refinement already placed the parts).
FINE_ITERATIONS = 2
#: With ``parts``: the band this many times wider, and these rounds. At a count asked for, the
#: boundaries are worth more work (lion-poses K = 30: 3.114 with the default band, 3.108 with 4
#: rounds, 3.101 with 4 rounds in a band twice as wide; horse-gallop K = 10 / 20 / 30 and
#: lion-poses K = 10 / 20 within 0.013 of the default width at 4 rounds).
PARTS_BAND_FACTOR = 2.0
PARTS_FINE_ITERATIONS = 4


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


def _fine_band(X, F, labels, graph, D, width: float, iterations: int = FINE_ITERATIONS) -> np.ndarray:
    """The refinement in a band of ``width`` around the propagated boundaries of the original mesh."""
    labels = nearrigid.merge_islands(graph, labels)
    band = _boundary_band(graph, labels, width)
    with _blas_threads(int(np.count_nonzero(band))):
        return nearrigid.refine(X, F, labels, D=D, graph=graph, active=band, max_iterations=iterations).labels


def _refine_parts(X, F, Xs, Fs, seg, params: PipelineParams, coarse_of_face, fine_graph=None):
    """The rigid-fit refinement and the part count on the mesh that was segmented: labels, history, error scale.

    ``max_error`` is the report's figure on the original mesh; the search runs on the coarse one,
    so the threshold is carried over by the ratio of the two errors of the starting parts (and
    :func:`pipeline.max_error.hold_max_error` checks it on the original mesh afterwards). With
    ``parts``, a fixed-K swap on the coarse mesh is kept if the original mesh's error of its
    labels (carried over, made connected) falls, and the swaps' data term weighs every coarse
    face by the original vertices it stands for (what that error counts): the coarse mesh's
    error alone let a swap raise the original's (horse-gallop at K = 20: 3.27 -> 3.29).
    """
    graph = nearrigid.dual_graph(Xs[0], Fs)
    scale, cap = 1.0, None
    if params.max_error is not None:
        from .max_error import error_scale, max_parts

        scale, cap = error_scale(X, F, Xs, Fs, seg.labels, coarse_of_face), max_parts(len(Fs))
    score = weight = None
    if params.parts is not None and coarse_of_face is not None and fine_graph is not None:
        score = nearrigid.propagated_error(X, F, fine_graph, coarse_of_face, len(Fs))
        weight = score.face_weight
    result = nearrigid.split_merge(Xs, Fs, seg.labels, parts=params.parts, max_error=params.max_error, D=seg.D, graph=graph,
                                   error_scale=scale, max_parts=cap, score=score, swap_weight=weight)
    return result.labels, result.history, scale
