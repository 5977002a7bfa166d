"""Dual graph of a triangle mesh, the deformation distance ``D_ij`` (Eq. 4) and Eq. 5 weights.

The dual graph has one node per face and one edge per pair of faces sharing a mesh edge.
Non-manifold edges (shared by three or more faces) link every pair of their faces, so nothing is
dropped and nothing crashes on messy input.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components

from . import gradients
from ..constants import GEOD_FLOOR_RTOL, GRADIENT_NOISE
from ..geometry import face_areas

#: Faces per block for the gradients and dual edges per block for ``D_ij``. Measured on a
#: 1.08M-face mesh (49 frames, busy 2-core machine): gradients 220-240 ms per frame for 4k-32k
#: blocks against 430 ms in one pass; ``D_ij`` 83 ms with 4k blocks, 145 ms with 64k, 300 ms in one.
FACE_CHUNK = 16384
EDGE_CHUNK = 4096



@dataclass(frozen=True)
class DualGraph:
    """Face adjacency with the reference-pose geometry of every dual edge.

    Attributes
    ----------
    pairs : (E, 2) int64
        Adjacent faces ``(i, j)`` with ``i < j``, sorted, unique.
    edge_vertices : (E, 2) int64
        The mesh edge the two faces share (for a pair sharing two edges, one of them).
    edge_length : (E,) float64
        Length of that shared edge in the reference pose (Eq. 8's ``edge_ij``).
    geod : (E,) float64
        ``Geod(f_i, f_j)``: distance between the two face centroids in the reference pose,
        floored at ``GEOD_FLOOR_RTOL`` times its mean so Eq. 4 never divides by zero.
    face_area : (m,) float64
    centroids : (m, 3) float64
    """

    pairs: np.ndarray
    edge_vertices: np.ndarray
    edge_length: np.ndarray
    geod: np.ndarray
    face_area: np.ndarray
    centroids: np.ndarray

    @property
    def n_faces(self) -> int:
        return len(self.face_area)

    @property
    def n_edges(self) -> int:
        return len(self.pairs)

    def matrix(self, weights) -> sp.csr_matrix:
        """Symmetric ``(m, m)`` sparse matrix with ``weights (E,)`` on every dual edge."""
        w = np.broadcast_to(np.asarray(weights, dtype=np.float64), (self.n_edges,))
        i, j = self.pairs[:, 0], self.pairs[:, 1]
        return sp.csr_matrix(
            (np.concatenate([w, w]), (np.concatenate([i, j]), np.concatenate([j, i]))),
            shape=(self.n_faces, self.n_faces),
        )

    def components(self, mask=None) -> tuple[int, np.ndarray]:
        """Connected components of the faces (optionally of the dual edges with ``mask`` True)."""
        pairs = self.pairs if mask is None else self.pairs[np.asarray(mask, dtype=bool)]
        return graph_components(self.n_faces, pairs[:, 0], pairs[:, 1])

    def label_components(self, labels) -> tuple[int, np.ndarray]:
        """Components of faces joined only across dual edges whose two faces share a label."""
        labels = np.asarray(labels)
        return self.components(labels[self.pairs[:, 0]] == labels[self.pairs[:, 1]])


def _undirected_components_kernel():
    """scipy's depth-first labelling behind ``connected_components(directed=False)``, or None if this scipy lacks it."""
    try:
        from scipy.sparse.csgraph._traversal import _connected_components_undirected as kernel

        # A private name: checked once on a small graph (0-1, 2, 3-4) against what it stands for,
        # so a scipy whose kernel takes other arguments or numbers otherwise takes the public path.
        # (indices, indptr) of the edges 0->1, 3->4 and of their reverses.
        forward = np.array([1, 4], dtype=np.int32), np.array([0, 1, 1, 1, 2, 2], dtype=np.int32)
        backward = np.array([0, 3], dtype=np.int32), np.array([0, 0, 1, 1, 1, 2], dtype=np.int32)
        labels = np.full(5, -1, dtype=np.int32)
        if int(kernel(*forward, *backward, labels)) != 3 or labels.tolist() != [0, 0, 1, 2, 2]:
            return None
    except Exception:  # ImportError where it is gone, TypeError where its arguments changed
        return None
    return kernel


_COMPONENTS_KERNEL = _undirected_components_kernel()
#: Up to this many edges :func:`graph_components` sorts both CSR patterns itself; on more,
#: scipy's linear-time transpose beats a second sort (1M faces: 0.12 s against 0.19 s).
_KERNEL_EDGES = 65536


def _csr_arrays(n: int, i, j):
    """``(indices, indptr)`` int32 of the ``(n, n)`` CSR pattern with an entry at ``(i[e], j[e])``, rows' entries in edge order.

    On up to 65536 nodes the rows are sorted as uint16: numpy's stable sort of 16-bit keys is a
    radix sort, the same order ~4x faster than the merge sort of int64 keys (4k-60k edges).
    """
    i = np.asarray(i)
    order = np.argsort(i.astype(np.uint16) if n <= 1 << 16 else i, kind="stable")
    indptr = np.zeros(n + 1, dtype=np.int32)
    np.cumsum(np.bincount(i, minlength=n), out=indptr[1:])
    return np.ascontiguousarray(np.asarray(j, dtype=np.int32)[order]), indptr


def graph_components(n: int, i, j) -> tuple[int, np.ndarray]:
    """``scipy.sparse.csgraph.connected_components(directed=False)`` of ``n`` nodes joined by the edges ``(i[e], j[e])``.

    The same count and labels (int32, components numbered in the order of their lowest node),
    without building sparse matrices: the searches ask for the components of small graphs
    thousands of times, where scipy's matrix construction, checks and transpose were most of the
    work. The graph's two CSR patterns (each edge both ways) go to :func:`pattern_components`;
    on large graphs ``connected_components`` itself. One direction per edge is enough.
    """
    i, j = np.asarray(i), np.asarray(j)
    forward = _csr_arrays(n, i, j)
    if _COMPONENTS_KERNEL is not None and len(i) <= _KERNEL_EDGES:
        return pattern_components(*forward, transpose=_csr_arrays(n, j, i))
    return _scipy_components(*forward)


def pattern_components(indices, indptr, transpose=None) -> tuple[int, np.ndarray]:
    """``connected_components(directed=False)`` of an ``(n, n)`` CSR pattern: count and ``(n,) int32`` labels.

    ``(indices, indptr)`` are int32; ``transpose`` is the transposed pattern's pair, ``None`` when
    the pattern is symmetric. Labels are numbered in the order of their lowest node, as scipy's:
    both patterns go straight to scipy's own depth-first labelling, the one
    ``connected_components`` runs on them after building the transpose; where this scipy has no
    such function, ``connected_components`` itself.
    """
    indices, indptr = np.asarray(indices, dtype=np.int32), np.asarray(indptr, dtype=np.int32)
    if _COMPONENTS_KERNEL is not None:
        t_indices, t_indptr = (indices, indptr) if transpose is None else transpose
        labels = np.full(len(indptr) - 1, -1, dtype=np.int32)  # unvisited
        count = _COMPONENTS_KERNEL(indices, indptr, t_indices, t_indptr, labels)
        if len(labels) == 0 or labels.min() >= 0:
            return int(count), labels
    return _scipy_components(indices, indptr)


def _scipy_components(indices, indptr) -> tuple[int, np.ndarray]:
    """``connected_components(directed=False)`` of the ``(n, n)`` CSR pattern ``(indices, indptr)``."""
    n = len(indptr) - 1
    return connected_components(sp.csr_matrix((np.ones(len(indices)), indices, indptr), shape=(n, n)), directed=False)


def dual_graph(V, F) -> DualGraph:
    """Build the dual graph of ``F`` with reference-pose geometry from ``V``.

    Parameters
    ----------
    V : (n, 3) float64
        Reference-pose positions.
    F : (m, 3) int64
        Any integer type; the edge keys are computed in int64 (int32 would wrap past 65536
        vertices).

    Returns
    -------
    DualGraph
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    m = len(F)
    # Corners in face order (face f's three edges at rows 3f..3f+2), so that a stable sort by
    # edge key alone leaves equal keys in face order: the (edge, face) order of a two-key
    # lexsort at half the cost.
    corner_edges = F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    corner_edges.sort(axis=1)
    owner = np.repeat(np.arange(m, dtype=np.int64), 3)
    # Collapsed faces (repeated vertex) produce self-edges; they share nothing meaningful.
    valid = corner_edges[:, 0] != corner_edges[:, 1]
    corner_edges, owner = corner_edges[valid], owner[valid]
    n = max(int(F.max()) + 1, len(V))
    key = corner_edges[:, 0] * n + corner_edges[:, 1]
    order = np.argsort(key, kind="stable")
    key, owner, corner_edges = key[order], owner[order], corner_edges[order]

    # Pair every face of an edge with every later face of the same edge; the offset loop runs
    # only up to the largest edge valence (2 on a manifold), never over edges.
    pieces, edge_of_piece = [], []
    offset = 1
    while offset < len(key):
        same = key[offset:] == key[:-offset]
        if not same.any():
            break
        idx = np.flatnonzero(same)
        pieces.append(np.stack([owner[idx], owner[idx + offset]], axis=1))
        edge_of_piece.append(corner_edges[idx])
        offset += 1
    if pieces:
        pairs = np.concatenate(pieces)
        shared = np.concatenate(edge_of_piece)
    else:
        pairs = np.empty((0, 2), dtype=np.int64)
        shared = np.empty((0, 2), dtype=np.int64)
    keep = pairs[:, 0] != pairs[:, 1]
    pairs, shared = np.sort(pairs[keep], axis=1), shared[keep]
    # Unique rows through one int64 key per pair (sorts like the rows, 1-D unique is ~10x faster
    # than np.unique(axis=0) on 1.6M pairs); return_index keeps the first occurrence as before.
    _, first = np.unique(pairs[:, 0] * np.int64(max(m, 1)) + pairs[:, 1], return_index=True)
    pairs, shared = pairs[first], shared[first]

    # (v1 + v2 + v3) / 3 in mean's order, without the (m, 3, 3) gather and its strided reduction.
    centroids = V[F[:, 0]] + V[F[:, 1]]
    centroids += V[F[:, 2]]
    centroids /= 3.0
    face_area = face_areas(V, F)
    edge_length = np.linalg.norm(V[shared[:, 0]] - V[shared[:, 1]], axis=1)
    geod = np.linalg.norm(centroids[pairs[:, 0]] - centroids[pairs[:, 1]], axis=1)
    if len(geod):
        floor = GEOD_FLOOR_RTOL * max(geod.mean(), np.finfo(np.float64).tiny)
        geod = np.maximum(geod, floor)
    return DualGraph(
        pairs=np.ascontiguousarray(pairs, dtype=np.int64),
        edge_vertices=np.ascontiguousarray(shared, dtype=np.int64),
        edge_length=edge_length,
        geod=geod,
        face_area=face_area,
        centroids=centroids,
    )


def donor_faces(graph: DualGraph, bad: np.ndarray) -> np.ndarray:
    """For every face, itself if good, else the nearest good face in dual-graph hops.

    Degenerate faces have meaningless Sumner frames; borrowing the gradient of the nearest good
    face keeps ``D_ij`` finite and lets the cut pass next to (not through) them. Faces in a
    component with no good face keep themselves.
    """
    m = graph.n_faces
    donor = np.arange(m, dtype=np.int64)
    bad = np.asarray(bad, dtype=bool)
    if not bad.any() or bad.all():
        return donor
    # One BFS from a virtual node tied to every good face gives each face its nearest good face.
    i, j = graph.pairs[:, 0], graph.pairs[:, 1]
    good = np.flatnonzero(~bad)
    rows = np.concatenate([i, j, np.full(len(good), m)])
    cols = np.concatenate([j, i, good])
    A = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(m + 1, m + 1))
    _, pred = breadth_first_order(A, m, directed=True, return_predecessors=True)
    pred = pred[:m]
    reached = pred >= 0
    # Pointer jumping up the BFS tree to the good face it started from: O(log depth) passes.
    up = np.where(reached & (pred != m), pred, np.arange(m))
    while True:
        nxt = up[up]
        if np.array_equal(nxt, up):
            break
        up = nxt
    donor[reached] = up[reached]
    return donor


def deformation_distance(frames, F, graph: DualGraph, progress=None) -> np.ndarray:
    """Deformation distance of every dual edge, Eq. 4.

    Parameters
    ----------
    frames : (T, n, 3) float64 or an iterable of (n, 3) arrays
        The first is the reference pose. Frames are consumed one at a time, so an iterator over
        frames read from disk works and memory stays O(m) beyond one frame's positions.
    F : (m, 3) int64
    graph : DualGraph
        From :func:`dual_graph` on the reference pose.
    progress : callable, optional
        ``progress(t, T)`` after each frame (``T`` is None for an iterator).

    Returns
    -------
    D : (E,) float64
        ``D_ij = max_t ||M_i^t - M_j^t||_F^2 / Geod(f_i, f_j)``.

    Notes
    -----
    Lee, Wang & Chen 2006, Eq. 4. Units: inverse length (the squared Frobenius norm is
    dimensionless, ``Geod`` is a length). Degenerate faces take the gradient of their nearest
    non-degenerate face (:func:`donor_faces`) so that every ``D_ij`` is finite. The one
    streamer of Eq. 1-4 (:class:`FrameGradients`, :class:`MaxDifference`), which
    :func:`nearrigid.paper.pooling.pool_deformation` and :func:`nearrigid.segment` use too.
    """
    total = len(frames) if hasattr(frames, "__len__") else None
    F = np.asarray(F, dtype=np.int64)
    D = np.zeros(graph.n_edges)
    grad = accumulate = None
    for t, X in enumerate(frames):
        if t == 0:
            grad, accumulate = FrameGradients(X, F, graph), MaxDifference(graph.pairs)
        else:
            accumulate(D, grad(X))
        if progress is not None:
            progress(t + 1, total)
    return finish_deformation_distance(D, graph)


def face_gradients(frames, F, graph: DualGraph):
    """Yield the ``(m, 3, 3)`` deformation gradients of each frame, degenerate faces replaced (a fresh array each).

    The first yielded value is the reference pose's (identity). Degenerate faces take the
    gradient of their nearest good face (:func:`donor_faces`).
    """
    F = np.asarray(F, dtype=np.int64)
    it = iter(frames)
    X0 = np.asarray(next(it), dtype=np.float64)
    grad = FrameGradients(X0, F, graph)
    yield grad(X0).copy()
    for X in it:
        yield grad(X).copy()


def finish_deformation_distance(D_numerator, graph: DualGraph) -> np.ndarray:
    """Eq. 4 from the accumulated ``max_t ||M_i - M_j||_F^2``: zero out round-off, divide by Geod.

    Numerators strictly below ``GRADIENT_NOISE`` are round-off and become 0; one equal to it is kept.
    """
    return np.where(D_numerator < GRADIENT_NOISE, 0.0, D_numerator) / graph.geod


def _blocks(n: int, size: int):
    return [(a, min(a + size, n)) for a in range(0, n, size)]


class FrameGradients:
    """Deformation gradients (Eq. 1-3) of one frame into a reused ``(m, 3, 3)`` buffer, block by block.

    Block-wise :class:`nearrigid.paper.gradients.GradientKernel` gives bit-for-bit the values of
    :func:`nearrigid.paper.gradients.frame_gradients` on all faces (every face is computed on
    its own); degenerate faces then take their donor's gradient (:func:`donor_faces`). The
    returned array is overwritten by the next call. ``inverse``: the ``(Vinv, degenerate)`` of
    :func:`nearrigid.paper.gradients.reference_frames_inverse` of ``(X0, F)`` if already computed.
    """

    def __init__(self, X0, F, graph: DualGraph, chunk: int = FACE_CHUNK, inverse=None):
        self.F = F
        self.Vinv, degenerate = gradients.reference_frames_inverse(X0, F) if inverse is None else inverse
        donor = donor_faces(graph, degenerate)
        self.donor = None if np.array_equal(donor, np.arange(len(F))) else donor
        self.blocks = _blocks(len(F), chunk)
        self.kernel = gradients.GradientKernel(self.Vinv, F, chunk)
        self.out = np.empty((len(F), 3, 3))

    def buffers(self) -> "FrameGradients":
        """A copy sharing the reference frames and donors, with its own buffers (for another thread)."""
        other = copy.copy(self)
        other.kernel = self.kernel.buffers()
        other.out = np.empty_like(self.out)
        return other

    def __call__(self, X) -> np.ndarray:
        Xt = np.ascontiguousarray(np.asarray(X, dtype=np.float64).T)
        out9 = self.out.reshape(len(self.F), 9)
        for a, b in self.blocks:
            self.kernel(Xt, a, b, out9[a:b])
        if self.donor is not None:
            return self.out[self.donor]
        return self.out


class MaxDifference:
    """``D = max(D, ||M_i - M_j||_F^2)`` over dual edges (Eq. 4's numerator), block by block into reused buffers.

    One subtraction and one ``einsum`` over the 9 entries per edge, whatever the block size, so
    the result does not depend on it.
    """

    def __init__(self, pairs: np.ndarray, chunk: int = EDGE_CHUNK):
        self.i = np.ascontiguousarray(pairs[:, 0])
        self.j = np.ascontiguousarray(pairs[:, 1])
        self.blocks = _blocks(len(pairs), chunk)
        size = min(chunk, len(pairs))
        self.a = np.empty((size, 9))
        self.b = np.empty((size, 9))
        self.sq = np.empty(size)

    def __call__(self, D: np.ndarray, M: np.ndarray) -> None:
        M9 = M.reshape(len(M), 9)
        for lo, hi in self.blocks:
            k = hi - lo
            a, b, sq = self.a[:k], self.b[:k], self.sq[:k]
            # mode="clip": the indices are faces of the mesh; "raise" buffers every take with out= (3x slower).
            np.take(M9, self.i[lo:hi], axis=0, out=a, mode="clip")
            np.take(M9, self.j[lo:hi], axis=0, out=b, mode="clip")
            np.subtract(a, b, out=a)
            np.einsum("ea,ea->e", a, a, out=sq)
            np.maximum(D[lo:hi], sq, out=D[lo:hi])


def robust_mean(values) -> float:
    """The ``avg(D)`` of Eq. 5 and Eq. 8: a mean that a handful of extreme edges cannot set.

    ``D_ij`` is heavy-tailed on real and simplified meshes (sliver faces spanning a joint stretch
    by factors of 50 or more; on the coarse horse the top 1% of the edges carry half of the plain
    mean). We winsorize at the 99th percentile. When that percentile is numerical noise (at or
    below 1e-9 of the largest value: all deformation sits in fewer than 1% of the edges, as at sharp
    rigid-skinned joints) nothing is clipped.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return 1.0
    top = v.max()
    clip = np.percentile(v, 99.0)
    if clip <= 1e-9 * top:
        clip = top
    mean = float(np.minimum(v, clip).mean())
    return mean if mean > 0 else 1.0


def combined_weights(graph: DualGraph, D, delta: float) -> np.ndarray:
    """Eq. 5 weight of every dual edge: ``delta Geod/avg(Geod) + (1-delta) D/avg(D)``.

    Parameters
    ----------
    graph : DualGraph
    D : (E,) float64
        From :func:`deformation_distance`.
    delta : float
        In [0, 1]; the paper uses 0.1-0.2.

    Returns
    -------
    w : (E,) float64, dimensionless and strictly positive when ``delta > 0``
        (an average edge of a rigid region weighs about ``delta``).
    """
    D = np.asarray(D, dtype=np.float64)
    geod_term = graph.geod / max(graph.geod.mean(), np.finfo(np.float64).tiny)
    w = delta * geod_term + (1.0 - delta) * D / robust_mean(D)
    # Dijkstra needs positive weights; delta = 0 with a rigid region would give exact zeros.
    return np.maximum(w, 1e-12)
