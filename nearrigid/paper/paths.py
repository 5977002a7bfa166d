"""Shortest paths on the dual graph (Eq. 5 distances) without the paper's all-pairs matrix.

The paper runs all-pairs shortest paths, ``O(m^2)`` memory, and names that as its main drawback.
Everything here is single- or multi-source Dijkstra (scipy's C implementation), plus a landmark
set whose distance rows stand in for the all-pairs matrix in the Eq. 7 averages.

The weight matrices are symmetric (:meth:`DualGraph.matrix` stores both directions of every
dual edge), so the searches run with ``directed=True``: the same distances, bit for bit (a
Dijkstra distance is the least floating-point path sum whichever way edges are listed), without
the transpose scipy builds on every ``directed=False`` call (~30 % of a search on the coarse mesh).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra


def multi_source_distance(W: sp.csr_matrix, sources, limit: float = np.inf) -> np.ndarray:
    """Distance from every face to the nearest face of ``sources``, one Dijkstra pass.

    Parameters
    ----------
    W : (m, m) sparse, symmetric, positive weights
    sources : (s,) int64
    limit : float
        Faces farther than this get ``inf`` (and are not explored).

    Returns
    -------
    (m,) float64, ``inf`` where unreachable or when ``sources`` is empty.
    """
    sources = np.asarray(sources, dtype=np.int64)
    if sources.size == 0:
        return np.full(W.shape[0], np.inf)
    return dijkstra(W, directed=True, indices=sources, min_only=True, limit=limit)


def add_sources(W: sp.csr_matrix, dist, sources) -> np.ndarray:
    """:func:`multi_source_distance` from more sources, given ``dist`` from the others: the same values, bit for bit.

    Parameters
    ----------
    W : (m, m) sparse, symmetric, positive weights
    dist : (m,) float64
        ``multi_source_distance(W, old)`` for some set ``old`` (not modified).
    sources : (s,) int64
        The faces added to ``old``.

    Returns
    -------
    (m,) float64, ``multi_source_distance(W, old | sources)``.

    Notes
    -----
    A Dijkstra distance is the least floating-point path sum, summed from the source (rounding
    is monotone, so Dijkstra finds that least sum exactly), so the distance from a union of
    sources is the smaller of the distances from its parts. A face changes only where the new
    sources are nearer than ``dist``, which is at most ``max(dist)``: the search from them stops
    there, about a fifth of a whole one on the coarse horse when the sources are the farthest
    faces, as the feature search's are. Where a new source had no old one in reach
    (``dist`` ``inf``) it searches its whole component.
    """
    dist = np.asarray(dist, dtype=np.float64)
    sources = np.asarray(sources, dtype=np.int64)
    if sources.size == 0:
        return dist.copy()
    reached = np.isfinite(dist)
    limit = float(dist[reached].max()) if reached[sources].all() else np.inf
    return np.minimum(dist, multi_source_distance(W, sources, limit))


def distance_rows(W: sp.csr_matrix, sources) -> np.ndarray:
    """``(s, m)`` distances from each of ``sources`` to every face (float32 to halve memory)."""
    sources = np.asarray(sources, dtype=np.int64)
    if sources.size == 0:
        return np.empty((0, W.shape[0]), dtype=np.float32)
    return dijkstra(W, directed=True, indices=sources).astype(np.float32)


def farthest_point_landmarks(W: sp.csr_matrix, n_landmarks: int, start, face_component=None, progress=None, start_rows=None):
    """Landmark faces by farthest-point sampling in the Eq. 5 metric, with their distance rows.

    Parameters
    ----------
    W : (m, m) sparse
    n_landmarks : int
        How many; capped at ``m``.
    start : (s,) int64
        Faces that are landmarks from the outset (the feature faces).
    face_component : (m,) int64, optional
        Component of each face; every component gets a landmark so that no face is ``inf`` away
        from all of them.
    progress : callable, optional
        ``progress(i, n)`` after each landmark.
    start_rows : (s, m) float32, optional
        ``distance_rows(W, start)`` when the caller has them (the clustering's feature rows):
        not searched again.

    Returns
    -------
    landmarks : (L,) int64
    rows : (L, m) float32
        ``rows[k, f] = Dis(landmarks[k], f)``.

    Notes
    -----
    Each new landmark is the face farthest from all current ones, so small parts (hoofs, tail
    tips) get landmarks once their distance exceeds the sampling radius. One Dijkstra per
    landmark; the rows are what the Eq. 7 averages need anyway.
    """
    m = W.shape[0]
    n_landmarks = int(min(max(n_landmarks, 1), m))
    start = np.asarray(start, dtype=np.int64).ravel()
    # Each start face once, in the order of its first occurrence.
    _, once = np.unique(start, return_index=True)
    once.sort()
    chosen = start[once].tolist()
    if face_component is not None:
        comp = np.asarray(face_component)
        covered = set(comp[chosen].tolist())
        _, first = np.unique(comp, return_index=True)
        chosen.extend(int(f) for f in first if comp[f] not in covered)
    if not chosen:
        chosen = [0]
    if start_rows is not None and once.size:
        rows = [np.asarray(start_rows, dtype=np.float32)[once]]
        if len(chosen) > once.size:
            rows.append(distance_rows(W, chosen[once.size:]))
    else:
        rows = [distance_rows(W, chosen)]
    nearest = np.concatenate(rows).min(axis=0).astype(np.float64)
    while len(chosen) < n_landmarks:
        f = int(np.argmax(nearest))
        if not nearest[f] > 0:
            break
        row = distance_rows(W, [f])
        rows.append(row)
        np.minimum(nearest, row[0], out=nearest)
        chosen.append(f)
        if progress is not None:
            progress(len(chosen), n_landmarks)
    return np.asarray(chosen, dtype=np.int64), np.concatenate(rows)
