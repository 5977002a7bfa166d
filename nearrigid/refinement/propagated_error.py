"""The rigidity error on a fine mesh of labels given on a coarse one, fast enough to score every move of a search."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .. import validate as _validate
from ..paper.clustering import merge_islands
from ..paper.dual_graph import DualGraph
from ..constants import UPDATE_MOMENTS_FRACTION
from ..rigidity import bbox_diagonal, per_mille_rms, rigidity_error, unit_face_areas, vertex_labels, vertex_shares

#: Largest per-vertex moment table kept (8 bytes each, 400 MB: the 67k-face horse of 49 frames needs 22M);
#: above it every call makes one pass over the frames.
_TABLE_VALUES = 50_000_000
#: Meshes of more vertices are scored on a fixed sample of this many (the 1.08M-face horse has
#: 540k: one exact score there takes ~1 s, 250 per --parts search).
_EXACT_VERTICES = 150_000
_SAMPLE_VERTICES = 100_000
#: Without the table: sums kept to update from, and updates chained before a full sum again.
_RECENT_SUMS = 8
_MAX_UPDATES = 32


@dataclass(frozen=True, eq=False)
class PropagatedError:
    """Result of :func:`propagated_error`: call it with coarse labels.

    Attributes
    ----------
    face_weight : (c,) float64
        Vertices of the fine mesh each coarse face stands for (every fine vertex shared equally
        by its faces, every fine face counted on its coarse face); they sum to the number of
        referenced fine vertices, what :func:`nearrigid.rigidity_error` averages over.
    """

    face_weight: np.ndarray
    _score: object

    def __call__(self, coarse_labels) -> float:
        """``(c,) int64`` coarse labels -> the rigidity error of their fine labels (per mille of the diagonal)."""
        return self._score(coarse_labels)


class _PartMoments:
    """Moments of the parts ``vp (n,)`` gives the vertices (of the sample, if any): ``self(vp, K) -> (K, width)``.

    From the per-vertex table when there is one; else from the recently summed (vertex labels,
    part moments, updates since a full sum): a search scores trials made from its current labels,
    which it scored before, so one of the recent sums is usually a few boundaries away.
    """

    def __init__(self, en, table, sample):
        self.en, self.table, self.sample = en, table, sample
        self.recent: list = []

    def __call__(self, vp, K: int) -> np.ndarray:
        use = np.flatnonzero(vp >= 0)
        if self.table is not None:
            return np.asarray(sp.csr_matrix((np.ones(len(use)), (vp[use], use)), shape=(K, len(vp))) @ self.table)
        recent, sample = self.recent, self.sample
        M, depth = None, 0
        if recent:
            moved_by = [np.flatnonzero(vp != vb) for vb, _, _ in recent]
            best = int(np.argmin([len(m) for m in moved_by]))
            moved, (vb, Mb, depth) = moved_by[best], recent[best]
            # Moments add: the nearest sum plus the vertices that changed part, in proportion to
            # those vertices; a bounded chain of updates keeps the round-off at a few ulps.
            if len(moved) <= UPDATE_MOMENTS_FRACTION * len(vp) and depth < _MAX_UPDATES:
                K_all = max(K, len(Mb))
                to, fro = vp[moved], vb[moved]
                col = np.arange(len(moved))
                gain, loss = to >= 0, fro >= 0
                change = sp.csr_matrix((np.r_[np.ones(gain.sum()), -np.ones(loss.sum())],
                                        (np.r_[to[gain], fro[loss]], np.r_[col[gain], col[loss]])), shape=(K_all, len(moved)))
                M = self.en.summed_moments(change, vertices=moved if sample is None else sample[moved])
                M[:len(Mb)] += Mb
                depth += 1
        if M is None:
            S = sp.csr_matrix((np.ones(len(use)), (vp[use], use)), shape=(K, len(vp)))
            M, depth = self.en.summed_moments(S, vertices=sample), 0
        recent.append((vp, M, depth))
        del recent[:-_RECENT_SUMS]
        return M[:K]


def face_map_weights(F, n: int, face_map, n_coarse: int | None):
    """``face_map`` checked and as int64, the coarse face count ``c`` and :attr:`PropagatedError.face_weight` ``(c,)``."""
    face_map = np.asarray(face_map)
    if face_map.shape != (len(F),) or not np.issubdtype(face_map.dtype, np.integer) or (len(F) and face_map.min() < 0):
        raise _validate.InputError(f"face_map: expected shape ({len(F)},) non-negative integers, got {face_map.shape} {face_map.dtype}")
    face_map = face_map.astype(np.int64, copy=False)
    c = int(face_map.max()) + 1 if n_coarse is None else int(n_coarse)
    return face_map, c, np.bincount(face_map, weights=vertex_shares(F, n), minlength=c)


def propagated_error(frames, faces, graph: DualGraph, face_map, n_coarse: int | None = None) -> PropagatedError:
    """The rigidity error of coarse labels carried to the fine mesh, as a function of the coarse labels.

    Parameters
    ----------
    frames : (T, n, 3) float64
        The fine animation, ``frames[0]`` the reference pose.
    faces : (m, 3) int64
    graph : DualGraph
        :func:`nearrigid.dual_graph` of the fine reference pose.
    face_map : (m,) int64
        Coarse face of every fine face (e.g. the nearest one), ``0..c-1``.
    n_coarse : int, optional
        ``c``, the coarse face count (default ``face_map.max() + 1``).

    Returns
    -------
    PropagatedError
        Called with ``coarse_labels (c,) int64``: :func:`nearrigid.rigidity_error` ``.overall``
        of ``compact(merge_islands(graph, coarse_labels[face_map]))``, the same to round-off;
        ``face_weight`` the fine vertices each coarse face stands for. On a mesh of more than
        ``_EXACT_VERTICES`` vertices, the same error over a fixed, seeded sample of
        ``_SAMPLE_VERTICES`` of them (islands not merged; the diagonal is the whole mesh's).

    Notes
    -----
    The Kavan et al. 2010 error (per mille of the bounding-box diagonal; every vertex follows the
    unweighted best rigid motion of the part holding most of its incident area, see
    :func:`nearrigid.vertex_labels`). Kabsch fits need only sums over a part's vertices of
    ``1, p, |p|^2, q_t, |q_t|^2, p q_t^T`` (frame-centred), so the per-vertex table of those
    moments is built once and each call is one sparse product with it and ``K T`` 3x3 polar
    decompositions, instead of the per-frame residual pass of :func:`rigidity_error` (several
    times slower on horse-gallop's 17k faces and 49 frames). The inputs are not modified.
    """
    from .energy import RigidEnergy

    X, F = _validate.as_mesh_animation(frames, faces)
    face_map, c, weight = face_map_weights(F, X.shape[1], face_map, n_coarse)
    n, T = X.shape[1], X.shape[0]
    V0 = X[0]
    diag = bbox_diagonal(V0)
    en = RigidEnergy(X, F, graph, np.zeros(graph.n_edges))
    # Moments are sums of squares in the input's units: far from unit scale they over- or
    # underflow, and the direct error is the safe path.
    moments = 1e-50 < diag < 1e50
    table = en.vertex_rows(np.arange(n)) if moments and n * en.columns.width <= _TABLE_VALUES else None
    area = unit_face_areas(V0, F)
    # A mesh too large to score exactly at every move: a fixed sample of its vertices, each with
    # its part from its own incident faces (no island merging). Every call uses the same sample,
    # so the scores of two labellings differ by what differs between them, not by sampling.
    sample = None
    if moments and table is None and n > _EXACT_VERTICES:
        referenced = np.flatnonzero(np.bincount(F.ravel(), minlength=n))
        sample = np.sort(np.random.default_rng(0).choice(referenced, min(_SAMPLE_VERTICES, len(referenced)), replace=False))
        in_sample = np.zeros(n, dtype=bool)
        in_sample[sample] = True
        near = np.flatnonzero(in_sample[F].any(axis=1))
        F_near, map_near, area_near = F[near], face_map[near], area[near]
    part_moments = _PartMoments(en, table, sample)

    def score(coarse_labels) -> float:
        coarse_labels = np.asarray(coarse_labels, dtype=np.int64)
        if sample is not None:
            vp = vertex_labels(V0, F_near, coarse_labels[map_near], area=area_near)[sample]
            K = int(coarse_labels.max()) + 1
        else:
            labels = _validate.compact_labels(merge_islands(graph, coarse_labels[face_map]))
            if not moments:
                return rigidity_error(X, F, labels).overall
            vp = vertex_labels(V0, F, labels, area=area)
            K = int(labels.max()) + 1
        use = np.count_nonzero(vp >= 0)
        sq = en.fit_moments(part_moments(vp, K))[2]
        return float(per_mille_rms(sq.sum(), use, T, diag))

    return PropagatedError(face_weight=weight, _score=score)
