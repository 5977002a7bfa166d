"""Deformation measured on the original faces, pooled onto a coarse mesh that segments them.

Quadric simplification leaves long triangles along limbs that span joints (on a 3k-face horse,
single coarse faces reach from knee to fetlock). Such a face's own deformation gradient mixes two
bones and its Eq. 4 distances put no barrier at the joint it contains. Measured on the original
faces instead, ``D_ij`` peaks in clean rings at the joints; pooling those values and the gradients
onto the coarse faces keeps the coarse segmentation cheap and the joints where they are.

Streaming: the original mesh is visited one frame at a time, and within a frame in blocks of
``FACE_CHUNK`` faces (gradients) and ``EDGE_CHUNK`` dual edges (``D_ij``). Memory beyond the
frames themselves is ``O(m + E)`` plus one frame of ``(m, 3, 3)`` gradients, never
``(T, m, 3, 3)``; the blocks keep the temporaries in cache, which on a 1M-face mesh is worth a
factor of 2-3 over whole-array passes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..constants import PARALLEL_FRAME_FACES
from .dual_graph import EDGE_CHUNK, FACE_CHUNK, DualGraph, FrameGradients, MaxDifference, dual_graph, finish_deformation_distance

@dataclass(frozen=True, eq=False)
class PooledDeformation:
    """Fine-mesh deformation and its coarse pooling.

    Attributes
    ----------
    fine_graph : DualGraph
    fine_D : (E_f,) float64
        Eq. 4 on the original mesh.
    coarse_gradients : (T, m_c, 3, 3) float64
        Area-weighted mean of the original faces' gradients per coarse face and frame (faces
        nearest to it); a coarse face no original face maps to takes the gradients of the
        original face nearest to its centroid.
    coarse_D : (E_c,) float64
        For each coarse dual edge ``(i, j)``: the largest fine ``D`` on any fine dual edge whose
        faces both map into ``{i, j}`` (inside ``i``, inside ``j`` or across them). A joint that
        lies inside a coarse face thus bars every path through that face.
    """

    fine_graph: DualGraph
    fine_D: np.ndarray
    coarse_gradients: np.ndarray
    coarse_D: np.ndarray


def _nearest_points(points: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Index of the nearest of ``points (n, 3)`` to each of ``queries (k, 3)``.

    Brute force for a few queries (typically tens of empty coarse faces; importing and building
    a k-d tree costs more), ``cKDTree`` beyond.
    """
    if len(queries) * len(points) > 50_000_000:
        from scipy.spatial import cKDTree

        return np.asarray(cKDTree(points).query(queries)[1], dtype=np.int64)
    sq = np.einsum("ij,ij->i", points, points)
    return np.asarray([int(np.argmin(sq - 2.0 * (points @ q))) for q in queries], dtype=np.int64)


def _stream_frames(frames, X0, F, fine: DualGraph, S, weight, size: tuple, progress, inverse=None):
    """Pooled gradients ``(T, m_c, 3, 3)`` and Eq. 4's numerator ``max_t ||M_i - M_j||^2 (E,)``, frame by frame.

    Frames are read here, in order, and handed to up to two threads (:func:`nearrigid.rotations._threads`),
    each with its own gradient buffers and its own running maximum; numpy releases the GIL in
    the blocks' kernels, so on two idle cores the pass takes about half the time. The maxima are
    merged at the end: a maximum does not depend on the order, so the result is the one-thread
    result bit for bit.
    """
    import queue
    from concurrent.futures import ThreadPoolExecutor

    from ..rotations import _threads

    T, m, mc = len(frames), len(F), S.shape[0]
    n_threads = _threads(T) if m >= PARALLEL_FRAME_FACES else 1
    pooled = np.empty((T, mc, 3, 3))
    first = FrameGradients(X0, F, fine, size[0], inverse=inverse)
    states = [(first if k == 0 else first.buffers(), MaxDifference(fine.pairs, size[1]), np.zeros(fine.n_edges))
              for k in range(n_threads)]
    free = queue.SimpleQueue()
    for state in states:
        free.put(state)

    def one(t, X):
        state = free.get()
        grad, accumulate, D = state
        M = grad(X)
        pooled[t] = (S @ M.reshape(m, 9)).reshape(mc, 3, 3) / weight[:, None, None]
        if t:
            accumulate(D, M)
        free.put(state)

    done = 0
    with ThreadPoolExecutor(n_threads) as pool:
        pending = []
        for t, X in enumerate(frames):
            pending.append(pool.submit(one, t, X))
            while pending and (len(pending) > n_threads or t == T - 1):  # at most one frame waiting per thread
                pending.pop(0).result()
                done += 1
                if progress is not None:
                    progress(done, T)
    D = states[0][2]
    for other in states[1:]:
        np.maximum(D, other[2], out=D)
    return pooled, D


def _graph_and_inverse(X0, F, fine_graph):
    """The dual graph of ``(X0, F)`` (``fine_graph`` if given) and, on a large mesh, the reference inverses (Eq. 2).

    From ``PARALLEL_FRAME_FACES`` faces the inverses are computed on a second thread while the
    graph is built (numpy releases the GIL in the sorts, gathers and ``inv``); below, they are
    left to :class:`FrameGradients` (``None``). The values are the same either way.
    """
    from ..rotations import _threads

    if len(F) < PARALLEL_FRAME_FACES or _threads(2) < 2:
        return (dual_graph(X0, F) if fine_graph is None else fine_graph), None
    from concurrent.futures import ThreadPoolExecutor

    from .gradients import reference_frames_inverse

    with ThreadPoolExecutor(1) as pool:
        inverse = pool.submit(reference_frames_inverse, X0, F)
        fine = dual_graph(X0, F) if fine_graph is None else fine_graph
        return fine, inverse.result()


def pool_deformation(frames, faces, coarse_graph: DualGraph, coarse_of_face, progress=None, *,
                     fine_graph: DualGraph | None = None, chunk: int | None = None) -> PooledDeformation:
    """One pass over the original frames: fine ``D_ij`` and the coarse pooled gradients and distances.

    Parameters
    ----------
    frames : (T, n, 3) float64, or a sequence of (n, 3) frames
        Original animation; frames are used one at a time (``frames[0]`` first, then iteration),
        so a lazy sequence that loads frames on access keeps one frame in memory.
    faces : (m, 3) int64
    coarse_graph : DualGraph
        Dual graph of the coarse mesh.
    coarse_of_face : (m,) int64
        Coarse face of every original face (nearest face in the reference pose).
    progress : callable, optional
        ``progress(t, T)`` per frame.
    fine_graph : DualGraph, optional
        :func:`nearrigid.paper.dual_graph.dual_graph` of ``(frames[0], faces)`` if already built.
    chunk : int, optional
        Faces and dual edges per block (memory and cache behaviour only; results do not depend
        on it).

    Returns
    -------
    PooledDeformation

    Notes
    -----
    ``fine_D`` is Eq. 4 (Lee, Wang & Chen 2006) on the original mesh, by the same streamer as
    :func:`nearrigid.paper.dual_graph.deformation_distance`. Peak memory beyond the frames: one frame
    of gradients ``(m, 3, 3)``, ``D (E,)``, the graph, and ``(T, m_c, 3, 3)`` pooled gradients.
    """
    F = np.asarray(faces, dtype=np.int64)
    cof = np.asarray(coarse_of_face, dtype=np.int64)
    X0 = np.asarray(frames[0], dtype=np.float64)
    fine, inverse = _graph_and_inverse(X0, F, fine_graph)
    m = len(F)
    mc = coarse_graph.n_faces
    rows, cols, vals = cof, np.arange(m), fine.face_area
    empty = np.flatnonzero(np.bincount(cof, minlength=mc) == 0)
    if empty.size:
        # A coarse face that is no original face's nearest (a sliver, a fold) would pool nothing,
        # a zero gradient that reads as a rotation unlike every neighbour's: it takes the gradients
        # of the original face nearest to its centroid instead.
        nearest = _nearest_points(fine.centroids, coarse_graph.centroids[empty])
        rows = np.concatenate([rows, empty])
        cols = np.concatenate([cols, nearest])
        vals = np.concatenate([vals, np.ones(empty.size)])
    S = sp.csr_matrix((vals, (rows, cols)), shape=(mc, m))
    weight = np.asarray(S.sum(axis=1)).ravel()
    weight[weight <= 0] = 1.0
    size = (FACE_CHUNK, EDGE_CHUNK) if chunk is None else (max(int(chunk), 1),) * 2
    pooled, D = _stream_frames(frames, X0, F, fine, S, weight, size, progress, inverse)
    fine_D = finish_deformation_distance(D, fine)

    a, b = cof[fine.pairs[:, 0]], cof[fine.pairs[:, 1]]
    inside = np.zeros(mc)
    same = a == b
    np.maximum.at(inside, a[same], fine_D[same])
    key = np.minimum(a, b).astype(np.int64) * mc + np.maximum(a, b)
    ci, cj = coarse_graph.pairs[:, 0], coarse_graph.pairs[:, 1]
    coarse_key = ci * mc + cj
    across = np.zeros(coarse_graph.n_edges)
    cross = ~same
    pos = np.searchsorted(coarse_key, key[cross])
    pos = np.clip(pos, 0, max(len(coarse_key) - 1, 0))
    hit = coarse_key[pos] == key[cross] if len(coarse_key) else np.zeros(0, bool)
    np.maximum.at(across, pos[hit], fine_D[cross][hit])
    coarse_D = np.maximum(across, np.maximum(inside[ci], inside[cj]))
    return PooledDeformation(fine_graph=fine, fine_D=fine_D, coarse_gradients=pooled, coarse_D=coarse_D)
