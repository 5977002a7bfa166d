"""``segment()``: the whole method of Lee, Wang & Chen 2006 (Sec. 2-3) on one animation."""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from .. import validate as _validate
from .boundary import cut_capacities, smooth_boundaries
from .clustering import cluster_faces
from ..constants import SMALL_PART_FRACTION
from ..geometry import face_max
from ..refinement.params import RefineParams
from ..unit_frame import unit_frame
from .dual_graph import FrameGradients, MaxDifference, combined_weights, dual_graph, finish_deformation_distance, robust_mean
from .features import extract_features

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SegmentParams:
    """Parameters of :func:`segment`, named as in the paper. All are dimensionless.

    Attributes
    ----------
    delta : float
        Eq. 5 weight of the geodesic term against the deformation term (paper: 0.1-0.2).
    epsilon : float
        Sec. 3.2 step 1: a face is deformable (set A) if one of its dual edges has
        ``D_ij / avg(D) > epsilon`` (paper: 0.3-0.8 on its own normalisation). ``avg(D)`` is the
        robust mean of :func:`nearrigid.paper.dual_graph.robust_mean`, so the value means the same on
        any mesh scale and tessellation.
    gamma : float
        Sec. 3.2 step 3: an influence region joins an existing partition when
        ``max_t ||N^t - N'^t||_F^2 <= gamma`` between the rotation parts of their average
        deformation gradients. ``||R1 - R2||_F^2 = 4 (1 - cos theta)``: 0.1 is about 13 degrees of
        relative rotation (paper: 0.4-1.6, i.e. 26-53 degrees, which merges real joints on
        moderately moving limbs).
    alpha : float
        Eq. 8 weight of the deformation term in the min-cut capacities (see
        :func:`nearrigid.paper.boundary.cut_capacities`).
    stop_area : float
        Sec. 3.2 stops when an influence region covers less than this fraction of the mesh area.
    band_width : float
        Half-width of the Sec. 3.4 smoothing band, in mean dual-edge lengths (``avg(Geod)``).
    n_landmarks : int or None
        Landmark faces standing in for the all-pairs matrix in the Eq. 7 averages; ``None`` uses
        every face (exact, ``O(m^2)`` memory).
    max_features : int
        Cap on feature faces.
    smooth : bool
        Run Sec. 3.4.
    """

    delta: float = 0.15
    epsilon: float = 1.0
    gamma: float = 0.1
    alpha: float = 0.5
    stop_area: float = 0.003
    band_width: float = 2.0
    n_landmarks: int | None = 256
    max_features: int = 256
    smooth: bool = True

    def __post_init__(self):
        checks = {
            "delta": 0.0 <= self.delta <= 1.0,
            "epsilon": self.epsilon > 0,
            "gamma": self.gamma >= 0,
            "alpha": 0.0 <= self.alpha <= 1.0,
            "stop_area": 0.0 <= self.stop_area < 1.0,
            "band_width": self.band_width >= 0,
            "n_landmarks": self.n_landmarks is None or self.n_landmarks >= 1,
            "max_features": self.max_features >= 1,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise _validate.InputError(f"invalid segment parameters: {', '.join(f'{k}={getattr(self, k)!r}' for k in bad)}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Segmentation:
    """Result of :func:`segment`.

    Attributes
    ----------
    labels : (m,) int64
        Part of every face, ``0..K-1``, each part one connected patch.
    feature_faces : tuple of (s_k,) int64
        Feature faces of every part (Sec. 3.2); a part created by the connectivity split or an
        island merge may have none.
    pairs : (E, 2) int64
        Dual edges (adjacent faces).
    D : (E,) float64
        Eq. 4 deformation distance of every dual edge (inverse length units).
    D_scale : float
        ``avg(D)`` used for normalising (robust mean).
    deformable : (m,) bool
        Set A of Sec. 3.2 step 1.
    face_deformation : (m,) float64
        Largest ``D_ij`` of each face to a neighbour (the paper's Fig. 2a heat map).
    params : SegmentParams
    timings : dict
        Seconds per stage.
    info : dict
        Counts: features, initial partitions, clustering iterations, splits, landmarks.
    paper_labels : (m,) int64
        The paper's parts (Sec. 3), before the refinement (equal to ``labels`` with
        ``method="paper"``).
    part_history : list of (int, float)
        ``(K, rigidity error)`` along the refinement's part-count search (empty for ``"paper"``).
    """

    labels: np.ndarray
    feature_faces: tuple
    pairs: np.ndarray
    D: np.ndarray
    D_scale: float
    deformable: np.ndarray
    face_deformation: np.ndarray
    params: SegmentParams
    timings: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    paper_labels: np.ndarray | None = None
    part_history: list = field(default_factory=list)

    @property
    def n_parts(self) -> int:
        return int(self.labels.max()) + 1


class _Stages:
    """Progress callbacks and seconds per stage of :func:`segment`."""

    def __init__(self, progress):
        self.progress, self.bars, self.timings, self._t0 = progress, {}, {}, 0.0

    def start(self, name: str):
        """Stage ``name`` begins: its progress bar (or None)."""
        self.bars[name] = self.progress(name) if self.progress is not None else None
        self._t0 = time.perf_counter()
        return self.bars[name]

    def stop(self, key: str) -> None:
        self.timings[key] = time.perf_counter() - self._t0


def _check_options(params, overrides: dict, method: str, parts, max_error, refine_params) -> SegmentParams:
    """The one place :func:`segment`'s options are checked: its :class:`SegmentParams` with ``overrides`` applied."""
    if refine_params is not None and not isinstance(refine_params, RefineParams):
        raise _validate.InputError(f"refine_params: expected a RefineParams, got {type(refine_params).__name__}")
    if method not in ("refined", "paper"):
        raise _validate.InputError(f"method: expected 'refined' or 'paper', got {method!r}")
    if (parts is not None or max_error is not None) and method != "refined":
        raise _validate.InputError("parts and max_error need method='refined'")
    if parts is not None and max_error is not None:
        raise _validate.InputError("parts and max_error: give one of them, not both")
    if parts is not None and (isinstance(parts, bool) or not isinstance(parts, (int, np.integer)) or parts < 1):
        raise _validate.InputError(f"parts: expected a positive integer, got {parts!r}")
    if max_error is not None and not (np.isfinite(max_error) and max_error >= 0):
        raise _validate.InputError(f"max_error: expected a finite rigidity error of 0 or more, got {max_error!r}")
    if params is None:
        return SegmentParams(**overrides)
    return SegmentParams(**{**params.to_dict(), **overrides}) if overrides else params


def _gradients_and_D(X, F, graph, gradients, deformation, length: float, bar):
    """``M (T, m, 3, 3)`` (Eq. 1-3, or the given gradients) and ``D (E,)`` (Eq. 4, or the given one scaled into the unit frame)."""
    T, m = X.shape[0], len(F)
    if gradients is None:
        M = np.empty((T, m, 3, 3))
        grad = FrameGradients(X[0], F, graph)
        for t in range(T):
            M[t] = grad(X[t])
            if bar is not None:
                bar(t + 1, T)
    else:
        M = np.asarray(gradients, dtype=np.float64)
        if M.shape != (T, m, 3, 3):
            raise _validate.InputError(f"gradients: expected shape {(T, m, 3, 3)}, got {M.shape}")
    if deformation is None:
        D = np.zeros(graph.n_edges)
        accumulate = MaxDifference(graph.pairs)
        for t in range(1, len(M)):
            accumulate(D, M[t])
        return M, finish_deformation_distance(D, graph)
    D = np.asarray(deformation, dtype=np.float64)
    if D.shape != (graph.n_edges,) or not np.all(np.isfinite(D)) or np.any(D < 0):
        raise _validate.InputError(f"deformation: expected {graph.n_edges} finite non-negative values, got shape {D.shape}")
    return M, D * length


def _clusters(graph, W, D, D_scale, feats, params: SegmentParams, stages: _Stages):
    """Sec. 3.3-3.4 from the features: Eq. 7 clustering, then the min-cut smoothing; compact labels and the clustering's counts."""
    bar = stages.start("clustering")
    labels, cinfo = cluster_faces(
        graph, W, feats.faces, feats.part, params.n_landmarks, min_area=SMALL_PART_FRACTION * params.stop_area * graph.face_area.sum(),
        progress=bar,
    )
    stages.stop("clustering")
    stages.start("boundary smoothing")
    if params.smooth and params.band_width > 0:
        cap = cut_capacities(graph, D, params.alpha, D_scale)
        labels = smooth_boundaries(graph, labels, cap, params.band_width * graph.geod.mean(), fixed=feats.faces)
    stages.stop("smoothing")
    return _validate.compact_labels(labels), cinfo


def segment(
    frames, faces, params: SegmentParams | None = None, progress=None, *, gradients=None, deformation=None,
    method: str = "refined", parts: int | None = None, max_error: float | None = None,
    refine_params: RefineParams | None = None, **overrides
) -> Segmentation:
    """Segment a deforming mesh into near-rigid parts (Lee, Wang & Chen 2006).

    Parameters
    ----------
    frames : (T, n, 3) float
        ``frames[0]`` is the reference pose; ``T >= 2``.
    faces : (m, 3) int
    params : SegmentParams, optional
    progress : callable, optional
        ``progress(stage: str)`` when a stage starts; it may return a callable ``(i, n)`` that
        then receives the stage's progress (frames, feature faces, landmark shortest paths).
    gradients : (T, m, 3, 3) float64, optional
        Per-face deformation gradients to use instead of computing Eq. 1-3 on ``faces`` (the
        pipeline passes gradients pooled from the original mesh, see
        :func:`nearrigid.paper.pooling.pool_deformation`).
    deformation : (E,) float64, optional
        ``D_ij`` per dual edge of ``faces`` (in :func:`nearrigid.paper.dual_graph.dual_graph` order) to
        use instead of Eq. 4 on ``faces``.
    method : {"refined", "paper"}
        ``"refined"`` (default): the paper's parts, then the global rigid-fit refinement and
        part count (:func:`nearrigid.refinement.split_merge.split_merge`); ``"paper"``: Sec. 2-3 only.
    parts : int, optional
        Exactly this many connected parts (``"refined"``).
    max_error : float, optional
        The fewest parts whose rigidity error is at most this (``"refined"``).
    refine_params : RefineParams, optional
        The refinement's parameters (``lam``, ``deformation_weight``, ``reach``, iterations,
        sweeps, ``part_cost``; ``"refined"``), default :class:`RefineParams()`.
    **overrides
        Any :class:`SegmentParams` field, e.g. ``segment(X, F, gamma=0.2)``.

    Returns
    -------
    Segmentation

    Notes
    -----
    Stages: deformation gradients (Eq. 1-3) and ``D_ij`` (Eq. 4); dual graph with Eq. 5 weights;
    feature faces with harmonic influence regions (Sec. 3.2); Eq. 7 clustering with the
    connectivity split (Sec. 3.3); min-cut smoothing with Eq. 8 capacities (Sec. 3.4). Nothing
    of size ``m x m`` is built unless ``n_landmarks=None``. Inputs are not modified. All of it
    runs in the unit frame of ``frames[0]`` (:func:`nearrigid.unit_frame.unit_frame`), so any
    finite coordinates work (1e-200 or 1e200); ``D``, ``D_scale`` and ``face_deformation`` are
    returned in the input's units (inverse length).
    """
    params = _check_options(params, overrides, method, parts, max_error, refine_params)
    X, F = _validate.as_mesh_animation(frames, faces)
    # Work in the reference's unit frame (areas of 1e200-unit meshes overflow); D_ij is an inverse
    # length, so a given one is scaled in and every one handed back is scaled out.
    frame = unit_frame(X[0])
    X = frame.to_unit(X)
    length = frame.scale
    stages = _Stages(progress)

    stages.start("dual graph")
    graph = dual_graph(X[0], F)
    stages.stop("dual_graph")

    bar = stages.start("deformation gradients")
    M, D = _gradients_and_D(X, F, graph, gradients, deformation, length, bar)
    D_scale = robust_mean(D)
    W = graph.matrix(combined_weights(graph, D, params.delta))
    face_def = face_max(graph.pairs, D, graph.n_faces)
    stages.stop("deformation")

    from .gradients import degenerate_faces

    bar = stages.start("feature faces")
    feats = extract_features(
        X[0], F, graph, W, D, D_scale, M, params.epsilon, params.gamma, params.stop_area, params.max_features,
        ~degenerate_faces(X[0], F), progress=bar,
    )
    del M
    stages.stop("features")
    labels, cinfo = _clusters(graph, W, D, D_scale, feats, params, stages)
    paper_labels = labels
    history = []
    if method == "refined":
        from ..refinement.split_merge import split_merge

        stages.start("rigid refinement")
        counted = split_merge(X, F, labels, parts=parts, max_error=max_error, D=D, graph=graph, refine_params=refine_params)
        labels, history = _validate.compact_labels(counted.labels), counted.history
        stages.stop("refinement")
    K = int(labels.max()) + 1
    feat_label = labels[feats.faces]
    info = {"features": int(len(feats.faces)), "initial_partitions": int(feats.part.max()) + 1 if len(feats.part) else 0,
            "deformable_faces": int(feats.deformable.sum()), **cinfo}
    log.info("segmented %d faces into %d parts (%d features)", len(F), K, len(feats.faces))
    return Segmentation(
        labels=labels,
        feature_faces=tuple(feats.faces[feat_label == k] for k in range(K)),
        pairs=graph.pairs,
        D=D / length,
        D_scale=float(D_scale / length),
        deformable=feats.deformable,
        face_deformation=face_def / length,
        params=params,
        timings=stages.timings,
        info=info,
        paper_labels=paper_labels,
        part_history=history,
    )
