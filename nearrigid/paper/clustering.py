"""Iterative face clustering (Lee et al. 2006, Eq. 7) with the connectivity split of Sec. 3.3."""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp

from ..constants import MAX_CLUSTER_ITERATIONS, MAX_SPLIT_ROUNDS
from .dual_graph import DualGraph
from .paths import distance_rows, farthest_point_landmarks

log = logging.getLogger(__name__)


class _Landmarks:
    """Distance rows from landmark faces and the cell (nearest landmark) of every face.

    ``avg(Dis(f, F_i))`` over all faces of a partition is approximated by replacing each member
    ``g`` with its nearest landmark ``l(g)``:
    ``avg_i(f) ~= sum_l Dis(f, l) a_il / sum_l a_il`` with ``a_il`` the area of the members of
    ``F_i`` in the cell of ``l``. The error per member is at most the cell radius (triangle
    inequality). With every face a landmark this is the exact form.
    """

    def __init__(self, W, n_landmarks, start, face_component, progress=None, start_rows=None):
        m = W.shape[0]
        if n_landmarks is None or n_landmarks >= m:
            self.faces = np.arange(m, dtype=np.int64)
            rows = distance_rows(W, self.faces)
        else:
            self.faces, rows = farthest_point_landmarks(W, n_landmarks, start, face_component, progress, start_rows)
        self.cell = np.argmin(rows, axis=0)
        # The rows kept with unreached faces (another component) at 1e30, not inf, so that the
        # averages' products with zero areas stay zero; once here, not in every Eq. 7 pass.
        self.rows = np.where(np.isfinite(rows), rows, np.float32(1e30))

    def averages(self, labels, n_parts, area) -> np.ndarray:
        """``(m, K)`` area-weighted average distance from every face to every partition."""
        L = len(self.faces)
        C = sp.csr_matrix((area, (self.cell, labels)), shape=(L, n_parts)).toarray()
        total = C.sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            avg = (self.rows.T @ C.astype(np.float32)) / total[None, :]
        avg[:, total <= 0] = np.inf
        return avg


def _assign(feature_dist, landmarks, area, features, feature_part, n_parts):
    """Eq. 7 iterations from ``F_i = P_i`` until no face changes partition."""
    labels = np.full(len(area), -1, dtype=np.int64)
    labels[features] = feature_part
    member = labels >= 0
    a = np.where(member, area, 0.0)
    # Feature faces only at first: the average over P_i.
    avg = landmarks.averages(np.where(member, labels, 0), n_parts, a)
    iterations = 0
    for iterations in range(1, MAX_CLUSTER_ITERATIONS + 1):
        new = np.argmin(np.minimum(feature_dist, avg), axis=1)
        new[features] = feature_part
        if np.array_equal(new, labels):
            break
        labels = new
        avg = landmarks.averages(labels, n_parts, area)
    else:
        log.warning("Eq. 7 clustering did not settle in %d iterations", MAX_CLUSTER_ITERATIONS)
    return labels, iterations


def cluster_faces(
    graph: DualGraph,
    W: sp.csr_matrix,
    features,
    feature_part,
    n_landmarks: int | None = 256,
    min_area: float = 0.0,
    progress=None,
) -> tuple[np.ndarray, dict]:
    """Partition all faces by Eq. 7, splitting partitions that fall apart (Sec. 3.3).

    Parameters
    ----------
    graph : DualGraph
    W : (m, m) sparse
        Eq. 5 weights.
    features : (s,) int64
        Feature faces.
    feature_part : (s,) int64
        Their initial partitions ``0..K0-1``.
    n_landmarks : int or None
        Landmarks for the ``avg(Dis(f, F_i))`` term; ``None`` uses every face (the exact
        all-pairs form, ``O(m^2)`` memory: small meshes only).
    min_area : float
        Parts smaller than this area join a neighbour (:func:`merge_small_parts`).
    progress : callable, optional
        ``progress(i, n)`` while the landmark shortest paths are computed.

    Returns
    -------
    labels : (m,) int64
        Partition of every face; each partition is one connected patch containing its feature
        faces (islands with no feature face are handed to a neighbour).
    info : dict
        ``iterations`` (Eq. 7 passes per round), ``splits`` (partitions split), ``landmarks``.

    Notes
    -----
    Eq. 7: a face joins the partition minimising ``min(min_p Dis(f, p), avg(Dis(f, F_i)))``.
    Averages are area-weighted (the paper averages over faces; area makes the result independent
    of tessellation density). After convergence each partition whose feature faces lie in
    different connected pieces is split, one new partition per piece, and Eq. 7 runs again
    (the paper's disjoint-set step).
    """
    features = np.asarray(features, dtype=np.int64)
    part = np.asarray(feature_part, dtype=np.int64).copy()
    area = graph.face_area
    _, comp = graph.components()
    feat_rows = distance_rows(W, features)
    # The features start the landmarks: their rows are not searched twice.
    landmarks = _Landmarks(W, n_landmarks, features, comp, progress, start_rows=feat_rows)
    info = {"iterations": [], "splits": 0, "landmarks": int(len(landmarks.faces))}
    for _ in range(MAX_SPLIT_ROUNDS):
        n_parts = int(part.max()) + 1
        feature_dist = np.full((graph.n_faces, n_parts), np.inf, dtype=np.float32)
        np.minimum.at(feature_dist.T, part, feat_rows)
        labels, its = _assign(feature_dist, landmarks, area, features, part, n_parts)
        info["iterations"].append(its)
        _, piece = graph.label_components(labels)
        # Feature faces of one partition found in several pieces: one new partition per piece.
        key = np.unique(np.stack([part, piece[features]], axis=1), axis=0)
        parts_with, counts = np.unique(key[:, 0], return_counts=True)
        if np.all(counts == 1):
            break
        new_part = part.copy()
        next_id = n_parts
        for pi in parts_with[counts > 1]:
            pieces_of = key[key[:, 0] == pi, 1]
            for pc in pieces_of[1:]:
                new_part[(part == pi) & (piece[features] == pc)] = next_id
                next_id += 1
        info["splits"] += int(next_id - n_parts)
        part = new_part
    else:
        log.warning("connectivity split did not settle in %d rounds", MAX_SPLIT_ROUNDS)
    labels = merge_islands(graph, labels, keep=features)
    if min_area > 0:
        labels = merge_small_parts(graph, labels, min_area)
    return labels, info


def merge_small_parts(graph: DualGraph, labels, min_area: float) -> np.ndarray:
    """Hand every part with less than ``min_area`` to the neighbour it shares most edge length with.

    A feature face whose partition keeps only a few faces after Eq. 7 (a joint ring's face, a
    sliver) is not a near-rigid part. Smallest parts go first; one pass per part at most.
    """
    labels = np.asarray(labels, dtype=np.int64).copy()
    i, j = graph.pairs[:, 0], graph.pairs[:, 1]
    while True:
        K = int(labels.max()) + 1
        part_area = np.bincount(labels, weights=graph.face_area, minlength=K)
        present = np.bincount(labels, minlength=K) > 0
        small = np.flatnonzero(present & (part_area < min_area))
        if small.size == 0:
            return labels
        li, lj = labels[i], labels[j]
        cross = li != lj
        S = sp.csr_matrix(
            (np.concatenate([graph.edge_length[cross]] * 2) + 1e-30, (np.concatenate([li[cross], lj[cross]]), np.concatenate([lj[cross], li[cross]]))),
            shape=(K, K),
        ).toarray()
        victim = small[np.argmin(part_area[small])]
        if S[victim].max() <= 0:
            return labels  # a whole small mesh component: nothing to join
        labels[labels == victim] = int(np.argmax(S[victim]))


def merge_islands(graph: DualGraph, labels, keep=None) -> np.ndarray:
    """Make every label one connected patch: stray pieces join the neighbour they share most edge with.

    Parameters
    ----------
    graph : DualGraph
    labels : (m,) int64
    keep : (s,) int64, optional
        Faces whose piece is the one a label keeps (feature faces); otherwise a label keeps its
        largest piece by area.

    Returns
    -------
    (m,) int64, a new array, not renumbered (labels may disappear; a mesh component whose pieces
    all lost out elsewhere gets a new label so that it is segmented too).
    """
    labels = np.asarray(labels, dtype=np.int64).copy()
    area = graph.face_area
    i, j = graph.pairs[:, 0], graph.pairs[:, 1]
    comp = None  # the mesh's components, found only if some label is in pieces
    keep = np.asarray([] if keep is None else keep, dtype=np.int64)
    while True:
        n_piece, piece = graph.label_components(labels)
        piece_label = np.zeros(n_piece, dtype=np.int64)
        piece_label[piece] = labels
        score = np.bincount(piece, weights=area, minlength=n_piece)
        score = score / max(score.max(), np.finfo(np.float64).tiny)
        score[np.unique(piece[keep])] += 2.0
        order = np.lexsort((-score, piece_label))
        main = np.zeros(n_piece, dtype=bool)
        main[order[np.r_[True, piece_label[order][1:] != piece_label[order][:-1]]]] = True
        if main.all():
            return labels
        if comp is None:
            _, comp = graph.components()
        piece_comp = np.zeros(n_piece, dtype=np.int64)
        piece_comp[piece] = comp
        # A mesh component with no main piece keeps its best piece under a fresh label.
        orphan = np.setdiff1d(np.unique(piece_comp), piece_comp[main])
        if orphan.size:
            best = np.lexsort((-score, piece_comp))
            best = best[np.r_[True, piece_comp[best][1:] != piece_comp[best][:-1]]]
            best = best[np.isin(piece_comp[best], orphan)]
            fresh = labels.max() + 1 + np.arange(len(best))
            remap = np.full(n_piece, -1)
            remap[best] = fresh
            labels = np.where(remap[piece] >= 0, remap[piece], labels)
            continue
        # Strays touching a main piece join the main neighbour with the longest shared edge.
        cross = piece[i] != piece[j]
        a, b = piece[i][cross], piece[j][cross]
        src = np.concatenate([a, b])
        dst = np.concatenate([b, a])
        w = np.concatenate([graph.edge_length[cross], graph.edge_length[cross]]) + 1e-30
        ok = ~main[src] & main[dst]
        S = sp.csr_matrix((w[ok], (src[ok], piece_label[dst[ok]])), shape=(n_piece, int(labels.max()) + 1))
        has = np.asarray(S.sum(axis=1)).ravel() > 0
        target = np.asarray(S.argmax(axis=1)).ravel()
        if not has.any():
            return labels
        labels = np.where(has[piece], target[piece], labels)
