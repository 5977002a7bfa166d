"""Min-cut boundary smoothing (Lee et al. 2006, Sec. 3.4, Eq. 8), on coarse and fine meshes."""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, dijkstra, maximum_flow

from .clustering import merge_islands
from ..constants import MAXFLOW_CAPACITY_SCALE
from .dual_graph import DualGraph, robust_mean

log = logging.getLogger(__name__)


def deformation_weight(D, D_scale: float) -> np.ndarray:
    """``avg(D) / (avg(D) + D_ij)``: 1 on rigid dual edges, falling towards 0 where ``D`` is large.

    The deformation factor of :func:`cut_capacities` (and of the refinement's boundary weight).
    """
    D = np.asarray(D, dtype=np.float64)
    scale = max(float(D_scale), np.finfo(np.float64).tiny)
    return scale / (scale + D)


def cut_capacities(graph: DualGraph, D, alpha: float, D_scale: float | None = None) -> np.ndarray:
    """Eq. 8 capacity of every dual edge, with the deformation term made cheap where ``D`` is large.

    ``Capacity_ij = alpha * avg(D) / (avg(D) + D_ij) + (1 - alpha) * edge_ij / avg(edge)``.

    Notes
    -----
    Eq. 8 as printed adds ``alpha D_ij / avg(D)``, which makes deforming edges *expensive* to cut,
    while the text asks for the cut to "pass through the deformable region with the smallest
    capacities" (as in Katz & Tal's ``1 / (1 + dist / avg(dist))``). We keep the two terms, their
    normalisation and ``alpha`` as the weight of the deformation term, and invert the deformation
    term so that it falls from 1 (rigid) towards 0 (strongly deforming).
    """
    D = np.asarray(D, dtype=np.float64)
    scale = robust_mean(D) if D_scale is None else D_scale
    edge = graph.edge_length / max(graph.edge_length.mean(), np.finfo(np.float64).tiny)
    return alpha * deformation_weight(D, scale) + (1.0 - alpha) * edge


def _min_cut(n_nodes, a, b, cap, source, sink):
    """Source side of the minimum s-t cut of an undirected graph with float capacities."""
    scale = MAXFLOW_CAPACITY_SCALE / max(cap.max(), np.finfo(np.float64).tiny)
    c = np.maximum(np.round(cap * scale), 1).astype(np.int32)
    rows = np.concatenate([a, b])
    cols = np.concatenate([b, a])
    C = sp.csr_matrix((np.concatenate([c, c]), (rows, cols)), shape=(n_nodes, n_nodes))
    C.sum_duplicates()
    flow = maximum_flow(C, source, sink).flow
    residual = (C - flow).tocsr()
    residual.data[residual.data < 0] = 0
    residual.eliminate_zeros()
    reach = breadth_first_order(residual, source, directed=True, return_predecessors=False)
    side = np.zeros(n_nodes, dtype=bool)
    side[reach] = True
    return side


def smooth_boundaries(graph: DualGraph, labels, capacity, band_width: float, fixed=None) -> np.ndarray:
    """Move every boundary between two parts onto the minimum cut of a band around it (Sec. 3.4).

    Parameters
    ----------
    graph : DualGraph
    labels : (m,) int64
    capacity : (E,) float64
        From :func:`cut_capacities`.
    band_width : float
        Half-width of the band, as a length (centroid-path distance in the reference pose).
    fixed : (s,) int64, optional
        Faces that keep their label (feature faces).

    Returns
    -------
    (m,) int64, a new array; every label stays one connected patch.

    Notes
    -----
    For each pair of adjacent parts ``(i, j)`` the band is the faces of ``i`` and ``j`` within
    ``band_width`` of their common boundary; faces of ``i`` (resp. ``j``) just outside the band,
    and fixed faces, are tied to the source (resp. sink). scipy's ``maximum_flow`` needs integer
    capacities: they are scaled to at most ``MAXFLOW_CAPACITY_SCALE`` and rounded up to 1.
    Pairs are processed one after the other on the updated labels.
    """
    labels = np.asarray(labels, dtype=np.int64).copy()
    fixed_mask = np.zeros(graph.n_faces, dtype=bool)
    if fixed is not None:
        fixed_mask[np.asarray(fixed, dtype=np.int64)] = True
    cap = np.asarray(capacity, dtype=np.float64)
    pi, pj = graph.pairs[:, 0], graph.pairs[:, 1]
    li, lj = labels[pi], labels[pj]
    crossing = li != lj
    part_pairs = np.unique(np.sort(np.stack([li[crossing], lj[crossing]], axis=1), axis=1), axis=0)
    # Only edges near some boundary can matter: restrict every pair's work to them.
    boundary_faces = np.unique(graph.pairs[crossing])
    # Both searches are on symmetric matrices (every edge stored both ways), so directed=True:
    # the same distances (see nearrigid.paper.paths) without scipy's transpose per search.
    G = graph.matrix(graph.geod)
    near = np.isfinite(dijkstra(G, directed=True, indices=boundary_faces, min_only=True, limit=band_width)) if boundary_faces.size else np.zeros(graph.n_faces, bool)
    local = near[pi] | near[pj]
    e_local = np.flatnonzero(local)
    moved = 0
    for a_label, b_label in part_pairs:
        la, lb = labels[pi[e_local]], labels[pj[e_local]]
        in_pair = ((la == a_label) | (la == b_label)) & ((lb == a_label) | (lb == b_label))
        e = e_local[in_pair]
        if e.size == 0:
            continue
        ea, eb = pi[e], pj[e]
        cross = labels[ea] != labels[eb]
        if not cross.any():
            continue
        faces = np.unique(np.concatenate([ea, eb]))
        index = np.full(graph.n_faces, -1, dtype=np.int64)
        index[faces] = np.arange(len(faces))
        sub = sp.csr_matrix(
            (np.concatenate([graph.geod[e], graph.geod[e]]), (np.concatenate([index[ea], index[eb]]), np.concatenate([index[eb], index[ea]]))),
            shape=(len(faces), len(faces)),
        )
        seeds = index[np.unique(np.concatenate([ea[cross], eb[cross]]))]
        dist = dijkstra(sub, directed=True, indices=seeds, min_only=True, limit=band_width)
        band = np.isfinite(dist) & ~fixed_mask[faces]
        is_a = labels[faces] == a_label
        # Nodes: band faces, then source (a side) and sink (b side).
        n_band = int(band.sum())
        if n_band == 0:
            continue
        node = np.where(band, np.cumsum(band) - 1, np.where(is_a, n_band, n_band + 1))
        na, nb = node[index[ea]], node[index[eb]]
        keep = ~((na >= n_band) & (nb >= n_band))
        na, nb, c = na[keep], nb[keep], cap[e][keep]
        touches_source = np.any((na == n_band) | (nb == n_band))
        touches_sink = np.any((na == n_band + 1) | (nb == n_band + 1))
        if not (touches_source and touches_sink):
            continue
        side = _min_cut(n_band + 2, na, nb, c, n_band, n_band + 1)
        band_faces = faces[band]
        new = np.where(side[:n_band], a_label, b_label)
        moved += int(np.count_nonzero(new != labels[band_faces]))
        labels[band_faces] = new
    log.debug("min-cut smoothing moved %d faces over %d boundaries", moved, len(part_pairs))
    return merge_islands(graph, labels, keep=fixed)
