"""Automatic feature-face extraction with harmonic influence regions (Lee et al. 2006, Sec. 3.2)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order

from ..constants import BAND_THICKNESS, HARMONIC_KEEP, MAX_REGION_TRIES, RIGID_SLACK, STOP_PATIENCE
from .dual_graph import DualGraph, pattern_components
from .paths import add_sources, multi_source_distance
from ..rotations import closest_rotation

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class Features:
    """Result of Sec. 3.2.

    Attributes
    ----------
    faces : (s,) int64
        Feature faces in extraction order.
    part : (s,) int64
        Initial partition of each feature face (``0..K0-1``): faces whose influence regions had
        similar average rotations (within ``gamma``) share a partition.
    deformable : (m,) bool
        Set A of step 1 (before influence regions were added to it).
    region_area : (s,) float64
        Area of each feature's influence region.
    """

    faces: np.ndarray
    part: np.ndarray
    deformable: np.ndarray
    region_area: np.ndarray


def deformable_faces(graph: DualGraph, D, epsilon: float, D_scale: float) -> np.ndarray:
    """Set A of Sec. 3.2 step 1: faces with a dual edge whose ``D_ij / avg(D)`` exceeds ``epsilon``.

    We threshold the normalised deformation distance alone, not the Eq. 5 sum: the geodesic term
    of Eq. 5 varies with tessellation (large coarse faces would land in A for being large).
    """
    over = np.asarray(D) / D_scale > epsilon
    A = np.zeros(graph.n_faces, dtype=bool)
    A[graph.pairs[over, 0]] = True
    A[graph.pairs[over, 1]] = True
    return A


def influence_region(V, F, component_faces, p: int, in_A, usable) -> np.ndarray:
    """Faces of the harmonic influence region of feature face ``p`` (Sec. 3.2, step 3).

    The field is 1 on the vertices of ``p``, 0 on the vertices of faces in A, harmonic elsewhere
    (``igl.harmonic``, cotangent Laplacian, on the component of ``p`` without degenerate faces).
    A face's value is the mean of its vertices'; the region is every face not in A whose value
    exceeds ``HARMONIC_KEEP`` (0.01, the paper's threshold), plus ``p``.

    Returns
    -------
    (r,) int64 face indices.
    """
    import igl

    comp = np.asarray(component_faces, dtype=np.int64)
    free = comp[~in_A[comp]]
    zero_faces = comp[in_A[comp]]
    if zero_faces.size == 0:
        # No deformable face bounds this component: the field is 1 everywhere on it.
        return free
    solve_faces = comp[usable[comp]]
    # np.unique(F[solve_faces], return_inverse=True) by marking: the same sorted vertices and local faces.
    mark = np.zeros(len(V), dtype=bool)
    mark[F[solve_faces]] = True
    verts = np.flatnonzero(mark)
    local = np.full(len(V), -1, dtype=np.int64)
    local[verts] = np.arange(len(verts))
    Fs = local[F[solve_faces]]
    # Sorted unique local vertices of p, and of A's faces but not p, in the solve: by marking
    # (local numbers increase with vertex numbers, so flatnonzero's order is the sorted one).
    at_one = np.zeros(len(V), dtype=bool)
    at_one[F[p]] = True
    at_zero = np.zeros(len(V), dtype=bool)
    at_zero[F[zero_faces]] = True
    at_zero &= ~at_one
    one, zero = local[np.flatnonzero(at_one & mark)], local[np.flatnonzero(at_zero & mark)]
    values = np.zeros(len(V))
    if zero.size == 0 or one.size == 0:
        values[verts] = 1.0 if one.size else 0.0
    else:
        b = np.concatenate([one, zero]).astype(np.int64)
        bc = np.concatenate([np.ones(len(one)), np.zeros(len(zero))])[:, None]
        h = igl.harmonic(np.ascontiguousarray(V[verts]), Fs, b, bc, 1)[:, 0]
        if not np.all(np.isfinite(h)):
            log.warning("harmonic field not finite near face %d; using the B-connected patch instead", p)
            h = np.where(np.isfinite(h), h, 0.0)
        values[verts] = h
    face_value = values[F[free]].mean(axis=1)
    region = free[face_value > HARMONIC_KEEP]
    if p not in region:
        region = np.append(region, p)
    return region


def _free_components(adjacency: sp.csr_matrix, blocked) -> np.ndarray:
    """Connected patch of every unblocked face (edge adjacency), ``-1`` on blocked faces.

    Patches are numbered ``0, 1, ...`` in the order of their lowest face (scipy's numbering on
    ``adjacency[free][:, free]``).
    """
    free = ~np.asarray(blocked, dtype=bool)
    label = np.full(len(free), -1, dtype=np.int64)
    if free.any():
        count, comp = pattern_components(*_masked_pattern(adjacency, free))
        # Blocked faces are components of their own in the masked pattern: skip their numbers.
        comp = comp[free]
        used = np.zeros(count, dtype=np.int64)
        used[comp] = 1
        label[free] = (np.cumsum(used) - 1)[comp]
    return label


def _masked_pattern(adjacency: sp.csr_matrix, keep) -> tuple[np.ndarray, np.ndarray]:
    """``(indices, indptr)`` int32: the CSR pattern of ``adjacency`` with only its entries between faces of ``keep``.

    ``keep`` is ``(m,) bool``. Rows keep their entries' order and the other faces become
    isolated nodes, so a search on it visits the faces of ``keep`` in the order the same
    search on ``adjacency[keep][:, keep]`` does, with face numbers, and a symmetric adjacency
    gives a symmetric pattern. Full-size masks instead of the submatrix: no index remapping and
    no scipy matrix construction, the cost of the per-iteration searches on the coarse mesh.
    (``take`` and ``compress``: with int32 indices and a mask, half the time of ``[]``.)
    """
    ok = keep.take(adjacency.indices)
    ok &= np.repeat(keep, np.diff(adjacency.indptr))
    at = np.zeros(len(ok) + 1, dtype=np.int32)
    np.cumsum(ok, out=at[1:])
    return adjacency.indices.compress(ok), at.take(adjacency.indptr)


def _large_free_faces(patch: np.ndarray, area, min_area: float) -> np.ndarray:
    """Unblocked faces whose unblocked patch (``patch`` from :func:`_free_components`) has ``min_area``.

    Only such a patch can still yield an influence region that passes the stop test, so the
    search ends when none is left rather than after a run of small regions elsewhere.
    """
    free = patch >= 0
    if not free.any():
        return free
    big = np.bincount(patch[free], weights=area[free]) >= min_area
    out = np.zeros(len(patch), dtype=bool)
    out[free] = big[patch[free]]
    return out


def _free_patch(adjacency: sp.csr_matrix, patch: np.ndarray, p: int) -> np.ndarray:
    """The unblocked faces edge-connected to ``p`` plus the blocked ring around them.

    The harmonic field is 0 on blocked faces, so solving on this patch instead of the whole
    component gives the same region at a fraction of the cost as the blocked set grows.
    """
    mask = patch == patch[p]
    ring = (adjacency @ mask.astype(np.float64)) > 0
    return np.flatnonzero(mask | ring)


def _thickness(graph: DualGraph, region) -> float:
    """Area over boundary length: half the width of a band, half the length of a tube piece."""
    inside = np.zeros(graph.n_faces, dtype=bool)
    inside[region] = True
    cut = inside[graph.pairs[:, 0]] != inside[graph.pairs[:, 1]]
    length = graph.edge_length[cut].sum()
    return float(graph.face_area[region].sum() / length) if length > 0 else np.inf


def _moving_with(graph: DualGraph, adjacency, region, p, rot, gamma, core_radius):
    """The part of ``region`` connected to ``p`` that rotates with ``p``'s neighbourhood.

    The paper calls an influence region "a near-rigid cluster"; the harmonic field alone spreads
    over whole bending areas (a spine, a tail) that no single rigid motion describes. We keep the
    faces whose rotation stays, in every frame, at or within ``gamma`` (squared Frobenius
    distance) of the projected mean rotation of the region's faces at or within ``core_radius`` of
    ``p`` — a
    physical radius, so the test means the same on coarse and fine tessellations, and a mean, so
    one noisy face cannot decide it. ``rot`` is ``(m, T * 9)``: each face's rotations, row-major.
    """
    region = np.asarray(region, dtype=np.int64)
    offset = graph.centroids[region] - graph.centroids[p]
    near = np.einsum("fk,fk->f", offset, offset)
    # Sorted and unique (the order of the area-weighted sum), by marking.
    member = np.zeros(graph.n_faces, dtype=bool)
    member[region[near <= core_radius**2]] = True
    member[p] = True
    core = np.flatnonzero(member)
    T = rot.shape[1] // 9
    ref = closest_rotation((graph.face_area[core] @ rot[core]).reshape(T, 3, 3)).reshape(T * 9)
    # Both are rotations: ||R - Q||_F^2 = 6 - 2 <R, Q>, per frame; the largest over frames.
    d = 6.0 - 2.0 * np.einsum("rtk,tk->rt", rot[region].reshape(len(region), T, 9), ref.reshape(T, 9)).min(axis=1)
    member[:] = False
    member[region[d <= gamma]] = True
    member[p] = True
    indices, indptr = _masked_pattern(adjacency, member)
    # The adjacency is symmetric, so a directed breadth-first search on it visits the nodes in
    # the order of an undirected one, without the transpose scipy builds for that.
    walk = sp.csr_matrix((np.ones(len(indices)), indices, indptr), shape=adjacency.shape)
    return breadth_first_order(walk, p, directed=True, return_predecessors=False).astype(np.int64)


class _FeatureSearch:
    """Steps 2-4 of Sec. 3.2: feature faces, their influence regions and the partitions they join."""

    def __init__(self, V, F, graph: DualGraph, W, M, gamma: float, stop_area: float, max_features: int, usable, progress):
        self.V, self.F, self.graph, self.W, self.M = V, F, graph, W, M
        self.gamma, self.stop_area, self.max_features, self.usable, self.progress = gamma, stop_area, max_features, usable, progress
        self.area = graph.face_area
        self.total_area = max(self.area.sum(), np.finfo(np.float64).tiny)
        self.core_radius = np.sqrt(stop_area * self.total_area)
        # Face-major (m, T * 9): one contiguous row per face for the many region gathers below.
        self.rot = np.ascontiguousarray(np.moveaxis(closest_rotation(M), 0, 1)).reshape(len(F), -1)
        self.adjacency = graph.matrix(1.0)
        # Per partition: area-weighted sum of gradients (T, 3, 3) and its projected rotation.
        self.part_sum: list[np.ndarray] = []
        self.part_rot: list[np.ndarray] = []
        self.feats, self.feat_part, self.feat_area, self.regions = [], [], [], []

    def add_region(self, region, p) -> None:
        """Feature ``p`` with its region: into the partition of the nearest average rotation within ``gamma``, else a new one."""
        a = self.area[region]
        S = np.einsum("r,trab->tab", a, self.M[:, region])
        N = closest_rotation(S)
        best, best_d = -1, np.inf
        if self.part_rot:
            d = ((np.stack(self.part_rot) - N[None]) ** 2).sum(axis=(2, 3)).max(axis=1)
            best = int(np.argmin(d))
            best_d = float(d[best])
        if best >= 0 and best_d <= self.gamma:
            self.part_sum[best] = self.part_sum[best] + S
            self.part_rot[best] = closest_rotation(self.part_sum[best])
            part = best
        else:
            self.part_sum.append(S)
            self.part_rot.append(N)
            part = len(self.part_sum) - 1
        self.feats.append(int(p))
        self.feat_part.append(part)
        self.feat_area.append(float(a.sum()))
        self.regions.append(np.asarray(region, dtype=np.int64))

    def grow(self, blocked, reject_bands: bool) -> None:
        """Steps 2-4 while a free patch could still hold a region of ``stop_area``; ``blocked`` plays A (updated in place)."""
        area, total_area, graph, adjacency = self.area, self.total_area, self.graph, self.adjacency
        small = 0
        # Eq. 5 distance from the blocked faces; the blocked set only grows, so each region's
        # faces are added to it as sources (add_sources) instead of searching from all again.
        dist, added = None, None
        for _ in range(MAX_REGION_TRIES):
            if len(self.feats) >= self.max_features or small >= STOP_PATIENCE:
                break
            patch = _free_components(adjacency, blocked)
            candidates = _large_free_faces(patch, area, self.stop_area * total_area)
            if not candidates.any():
                break
            dist = multi_source_distance(self.W, np.flatnonzero(blocked)) if dist is None else add_sources(self.W, dist, added)
            p = int(np.argmax(np.where(candidates, dist, -1.0)))
            region = influence_region(self.V, self.F, _free_patch(adjacency, patch, p), p, blocked, self.usable)
            region = _moving_with(graph, adjacency, region, p, self.rot, RIGID_SLACK * self.gamma, self.core_radius)
            # A band along the regions found so far (a joint ring) is not a part of its own.
            band = reject_bands and _thickness(graph, region) < BAND_THICKNESS * self.core_radius
            blocked[region] = True
            added = region
            if band or (area[region].sum() < self.stop_area * total_area and np.isfinite(dist[p])):
                small += 1
                continue
            small = 0
            self.add_region(region, p)
            if self.progress is not None:
                self.progress(len(self.feats), self.max_features)

    def cover_components(self, n_comp: int, comp, A0) -> None:
        """A mesh component without a feature face gets one: its face farthest from A (its lowest-numbered on a tie)."""
        covered = np.zeros(n_comp, dtype=bool)
        covered[comp[np.asarray(self.feats, dtype=np.int64)]] = True
        if covered.all():
            return
        comp_faces = np.split(np.argsort(comp, kind="stable"), np.cumsum(np.bincount(comp, minlength=n_comp))[:-1])
        dist = multi_source_distance(self.W, np.flatnonzero(A0))
        for c in np.flatnonzero(~covered):
            faces = comp_faces[c]
            d = np.where(np.isfinite(dist[faces]), dist[faces], 0.0)
            p = int(faces[np.argmax(d)])
            self.add_region(np.array([p]), p)


def extract_features(
    V,
    F,
    graph: DualGraph,
    W: sp.csr_matrix,
    D,
    D_scale: float,
    M,
    epsilon: float,
    gamma: float,
    stop_area: float,
    max_features: int,
    usable,
    extend_into_A: bool = True,
    progress=None,
) -> Features:
    """Feature faces and their initial partitions (Lee et al. 2006, Sec. 3.2, steps 1-4).

    Parameters
    ----------
    V : (n, 3) float64
        Reference pose.
    F : (m, 3) int64
    graph : DualGraph
    W : (m, m) sparse
        Eq. 5 weights on the dual graph.
    D : (E,) float64
        Eq. 4 deformation distances; ``D_scale`` is their ``avg(D)``.
    M : (T, m, 3, 3) float64
        Deformation gradients (degenerate faces already replaced).
    epsilon, gamma, stop_area : float
        Deformable threshold on ``D_ij / avg(D)``; merge threshold on
        ``max_t ||N_R^t - N_j^t||_F^2`` between rotation parts of average gradients (at most 8;
        ``4 (1 - cos theta)`` for a relative rotation theta); stop when an influence region covers
        less than this fraction of the total area.
    max_features : int
        Safety cap on the number of feature faces.
    usable : (m,) bool
        Non-degenerate faces (the harmonic solve skips the others).
    extend_into_A : bool
        Run the second pass inside A (see Notes).
    progress : callable, optional
        ``progress(i, max_features)`` after each feature face.

    Returns
    -------
    Features

    Notes
    -----
    Step 2 picks the face of B farthest (Eq. 5 shortest path) from A; the distances come from
    one multi-source Dijkstra per pass, then from each new region's faces only
    (:func:`nearrigid.paper.paths.add_sources`, the same values). Step 3 averages the region's gradients per frame, area-weighted, and takes the
    closest rotation (Moakher's projected mean). Regions merge into the existing partition with the
    nearest average rotation when at or within ``gamma``. Choices where the paper is vague or fails on
    real data, each measured on horse-gallop, the lion and the synthetic shapes:

    - an influence region is the harmonic region (1 on ``p``, 0 on A, keep > 0.01) cut down to
      the faces rotating with ``p``'s neighbourhood within ``RIGID_SLACK * gamma``
      (:func:`_moving_with`), so a gently bending spine or tail is not one "rigid" region;
    - a region below ``stop_area`` is skipped (its faces join A) rather than ending the search:
      one small pocket found early would otherwise end it while large parts are unexplored. The
      search ends when no unblocked patch of ``stop_area`` is left (candidates for ``p`` are
      taken from such patches only), or after ``STOP_PATIENCE`` small regions in a row. Measured
      on the subdivided horse ladder: K 30/30/26/32 over 17k-1.08M faces, against 20/10/20/15
      when stopping after 10 small regions in a row;
    - with ``extend_into_A`` a second pass grows regions inside A itself, bounded by the regions
      found, so a long region that deforms everywhere (a lion's tail: all of it is in A) gets
      features; regions thinner than ``BAND_THICKNESS * sqrt(stop_area * area)`` (joint rings)
      are rejected;
    - the average gradient of a partition is the projected mean over all of its regions' faces;
      a mesh component with no feature face after the loop gets one (its face farthest from A;
      on a tie, as on a component A does not reach, its lowest-numbered one), so every component
      is segmented.
    """
    F = np.asarray(F, dtype=np.int64)
    m = len(F)
    n_comp, comp = graph.components()
    A0 = deformable_faces(graph, D, epsilon, D_scale)
    search = _FeatureSearch(V, F, graph, W, M, gamma, stop_area, max_features, usable, progress)
    # Phase 1, the paper's: features in B, regions bounded by A.
    search.grow(A0.copy(), reject_bands=False)
    # Phase 2: a long region that deforms everywhere (a tail bending along its length) is all in A
    # and would get no feature: grow rigid regions in what no region covers, bounded by the
    # regions; joint rings are rejected as bands.
    if extend_into_A:
        assigned = np.zeros(m, dtype=bool)
        if search.regions:
            assigned[np.concatenate(search.regions)] = True
        search.grow(assigned, reject_bands=True)
    search.cover_components(n_comp, comp, A0)
    feats, feat_part, feat_area, part_sum = search.feats, search.feat_part, search.feat_area, search.part_sum
    log.debug("%d feature faces in %d partitions", len(feats), len(part_sum))
    return Features(
        faces=np.asarray(feats, dtype=np.int64),
        part=np.asarray(feat_part, dtype=np.int64),
        deformable=A0,
        region_area=np.asarray(feat_area),
    )
