"""Part counts on the refinement's energy: split the part whose split lowers it most, merge the pair that raises it least."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from . import _validate
from .clustering import merge_islands
from .constants import REFINE_MAX_ITERATIONS, SPLIT_CANDIDATES, SPLIT_OVERSHOOT, SPLIT_ITERATIONS, SPLIT_MERGE_PART_COST, SPLIT_MERGE_STEP_ITERATIONS
from .dual_graph import DualGraph, dual_graph
from .part_swap import part_swap
from .refine import RigidEnergy, refine
from .rigidity import fit_weighted_rigid_motions, rigidity_error, vertex_labels

log = logging.getLogger(__name__)


class UnreachablePartCount(_validate.InputError):
    """The asked part count cannot be made of connected parts; ``nearest`` is the closest that can."""

    def __init__(self, message: str, nearest: int):
        super().__init__(message)
        self.nearest = int(nearest)


@dataclass(frozen=True)
class PartCount:
    """Result of :func:`split_merge`.

    Attributes
    ----------
    labels : (m,) int64
        ``0..K-1``, every part one connected patch.
    history : list of (int, float)
        ``(K, rigidity error)`` after every step, the start first (Kavan et al. form, per mille of
        the bounding-box diagonal, :func:`nearrigid.rigidity_error`).
    energy : float
        Refinement energy of ``labels``.
    """

    labels: np.ndarray
    history: list
    energy: float

    @property
    def n_parts(self) -> int:
        return int(self.labels.max()) + 1


def _part_data(en: RigidEnergy, labels, K):
    _, _, sq = en.fit(labels, K, residuals=True)
    return sq * en.scale / (en.total_area * en.T)


def _merge_costs(en: RigidEnergy, labels, K):
    """Adjacent part pairs ``(P, 2)`` and the energy change of merging each (rigid fit of the union)."""
    g = en.graph
    li, lj = labels[g.pairs[:, 0]], labels[g.pairs[:, 1]]
    cross = li != lj
    lo, hi = np.minimum(li[cross], lj[cross]), np.maximum(li[cross], lj[cross])
    key, inv = np.unique(lo * K + hi, return_inverse=True)
    pairs = np.stack([key // K, key % K], axis=1)
    if len(pairs) == 0:
        return pairs, np.zeros(0)
    saved = np.bincount(inv, weights=en.pair_weight[cross], minlength=len(key))
    if en.face_moments is not None:
        # Moments add: a union's fit comes from its two parts' sums, no per-face work per pair.
        M = en.part_moments(np.arange(len(labels)), labels, K)
        sq_part = en.fit_moments(M)[2]
        sq = en.fit_moments(M[pairs[:, 0]] + M[pairs[:, 1]])[2]
        norm = en.scale / (en.total_area * en.T)
        return pairs, (sq - sq_part[pairs[:, 0]] - sq_part[pairs[:, 1]]) * norm - saved
    # Faces of both parts of every pair, as membership entries (pair, face).
    order = np.argsort(labels, kind="stable")
    start = np.searchsorted(labels[order], np.arange(K + 1))
    size = np.diff(start)
    pair_of, face_of = [], []
    for side in (0, 1):
        lab = pairs[:, side]
        n = size[lab]
        offset = np.repeat(start[lab] - np.concatenate([[0], np.cumsum(n)[:-1]]), n)
        pair_of.append(np.repeat(np.arange(len(pairs)), n))
        face_of.append(order[offset + np.arange(n.sum())])
    pair_of, face_of = np.concatenate(pair_of), np.concatenate(face_of)
    _, _, sq = fit_weighted_rigid_motions(en.X, np.repeat(pair_of, 3), en.F[face_of].ravel(), np.repeat(en.area[face_of] / 3.0, 3),
                                          len(pairs), residuals=True)
    data = _part_data(en, labels, K)
    union = sq * en.scale / (en.total_area * en.T)
    return pairs, union - data[pairs[:, 0]] - data[pairs[:, 1]] - saved


def _split(en: RigidEnergy, labels, k: int, data_k: float):
    """Two rigid motions inside part ``k``, cut by a binary graph cut: ``(gain, faces, side)`` or None."""
    import maxflow

    g = en.graph
    faces = np.flatnonzero(labels == k)
    if len(faces) < 2:
        return None
    loc = np.full(g.n_faces, -1, dtype=np.int64)
    loc[faces] = np.arange(len(faces))
    a, b = loc[g.pairs[:, 0]], loc[g.pairs[:, 1]]
    inside = (a >= 0) & (b >= 0)
    a, b, w = a[inside], b[inside], en.pair_weight[inside]
    sub = DualGraph(pairs=np.stack([a, b], axis=1), edge_vertices=np.zeros((len(a), 2), dtype=np.int64),
                    edge_length=g.edge_length[inside], geod=np.ones(len(a)), face_area=en.area[faces], centroids=np.zeros((len(faces), 3)))
    # Start: halves across the part's principal axis (a limb splits across its joint).
    area = en.area[faces]
    c = g.centroids[faces]
    mu = (area[:, None] * c).sum(axis=0) / area.sum()
    cov = ((c - mu).T * area) @ (c - mu)
    proj = (c - mu) @ np.linalg.eigh(cov)[1][:, -1]
    o = np.argsort(proj)
    side = np.zeros(len(faces), dtype=np.int64)
    side[o[np.searchsorted(np.cumsum(area[o]), 0.5 * area.sum()):]] = 1
    tri = en.F[faces].ravel()
    side = merge_islands(sub, side)
    if side.max() != 1 or side.min() != 0:
        return None
    moments = en.face_moments is not None

    def fit2(side, residuals=False):
        if moments:
            out = en.fit_moments(en.part_moments(faces, side, 2))
            return out if residuals else out[:2]
        return fit_weighted_rigid_motions(en.X, np.repeat(side, 3), tri, np.repeat(area / 3.0, 3), 2, residuals=residuals)

    for _ in range(SPLIT_ITERATIONS):
        R, t = fit2(side)
        cost = en.face_costs(faces, R, t)
        gc = maxflow.Graph[float](len(faces), len(a))
        ids = gc.add_nodes(len(faces))
        gc.add_edges(ids[a], ids[b], w, w)
        u = cost[:, 1] - cost[:, 0]
        gc.add_grid_tedges(ids, np.maximum(u, 0.0), np.maximum(-u, 0.0))
        gc.maxflow()
        new = merge_islands(sub, gc.get_grid_segments(ids).astype(np.int64))
        # A rigid part has nothing to gain from two motions and collapses to one side: keep the
        # last two-patch split (a count asked for must still be reached).
        if new.min() != 0 or new.max() != 1 or np.array_equal(new, side):
            break
        side = new
    if not _two_patches(sub, side):
        return None
    _, _, sq = fit2(side, residuals=True)
    halves = float(sq.sum()) * en.scale / (en.total_area * en.T)
    gain = data_k - halves - float(w[side[a] != side[b]].sum())
    return gain, faces, side


def _two_patches(sub: DualGraph, side) -> bool:
    n, _ = sub.label_components(side)
    return n == 2


def _best_split(en, labels, K, cache: dict):
    """The best split among the parts with the largest data terms; ``cache`` keeps each part's by its faces."""
    data = _part_data(en, labels, K)
    order = np.argsort(-data)
    best = None
    for start in range(0, K, SPLIT_CANDIDATES):  # the next candidates only if none of these splits
        for k in order[start:start + SPLIT_CANDIDATES]:
            key = np.flatnonzero(labels == k).tobytes()
            if key not in cache:
                cache[key] = _split(en, labels, int(k), float(data[k]))
            s = cache[key]
            if s is not None and (best is None or s[0] > best[0]):
                best = s
        if best is not None:
            return best
    return None


def _error(en, labels) -> float:
    """:func:`nearrigid.rigidity_error` ``.overall`` of ``labels``, the same to round-off.

    Every step of the search records it: from the vertex moments the per-part Kabsch residuals
    are one sparse product and ``K T`` 3x3 fits, not the per-frame, per-part residual loop.
    """
    labels = _validate.compact_labels(labels)  # vertex ties go to the lowest part: number as rigidity_error does
    V0 = en.X[0]
    diag = float(np.linalg.norm(V0.max(axis=0) - V0.min(axis=0))) or 1.0
    # Moments are sums of squares in the input's units; rigidity_error works in the unit frame,
    # so far from unit scale (where those sums would over- or underflow) it is the safe path.
    if en.face_moments is None or not 1e-50 < diag < 1e50:
        return rigidity_error(en.X, en.F, labels).overall
    vp = vertex_labels(V0, en.F, labels)
    use = np.flatnonzero(vp >= 0)
    S = sp.csr_matrix((np.ones(len(use)), (vp[use], use)), shape=(int(labels.max()) + 1, en.X.shape[1]))
    sq = en.fit_moments(np.asarray(S @ en.vertex_moments))[2]
    return 1000.0 * float(np.sqrt(sq.sum() / (3 * len(use) * en.T))) / diag


def split_merge(frames, faces, labels, *, parts: int | None = None, max_error: float | None = None,
                part_cost: float = SPLIT_MERGE_PART_COST, D=None, graph: DualGraph | None = None,
                energy: RigidEnergy | None = None, error_scale: float = 1.0, max_parts: int | None = None,
                score=None, **refine_options) -> PartCount:
    """Change the number of parts by splits and merges on the refinement energy, refining after each.

    Parameters
    ----------
    frames : (T, n, 3) float64
    faces : (m, 3) int64
    labels : (m,) int64
        Starting parts (e.g. :func:`nearrigid.segment`'s with ``method="paper"``), refined first.
    parts : int, optional
        Exactly this many connected parts.
    max_error : float, optional
        The fewest parts whose rigidity error is at most this (per mille of the diagonal).
    part_cost : float
        Without ``parts`` or ``max_error``: a split is made if it lowers the energy by more than
        this, a merge if it raises it by less (both dimensionless, tessellation independent).
    D, graph, energy
        As in :func:`nearrigid.refine.refine`.
    error_scale : float
        ``max_error`` is compared with ``error_scale`` times the error here (a coarse mesh's
        error against the original's).
    max_parts : int, optional
        With ``max_error``: split no further than this many parts (the error may then stay
        above ``max_error``; the history shows it).
    score : callable, optional
        With ``parts``: ``score(labels) -> float``; a fixed-K swap (:func:`nearrigid.part_swap`)
        is kept only if it lowers ``E`` and does not raise this (default: the rigidity error on
        this mesh; a coarse mesh's caller can give the original mesh's).
    **refine_options
        Passed on to :func:`nearrigid.refine.refine` (``lam``, ``alpha``, ...).

    Returns
    -------
    PartCount

    Raises
    ------
    UnreachablePartCount
        ``parts`` below the mesh's number of components, above its number of faces, or not
        reached because no part can be split into two connected patches.

    Notes
    -----
    A split fits two rigid motions inside a part (started from halves across its principal axis)
    and alternates fits with a binary graph cut of the same energy; the part among the
    ``SPLIT_CANDIDATES`` with the largest data term whose split lowers ``E`` most is split. A
    merge's cost comes from the union's rigid fit (weighted moments, no per-vertex work). Every
    step is followed by a short :func:`nearrigid.refine.refine`; with ``parts``, once K is
    reached, :func:`nearrigid.part_swap` moves cuts at that K; the result gets a full refinement.
    """
    X, F = _validate.as_mesh_animation(frames, faces)
    L = _validate.as_labels(labels, len(F)).copy()
    graph = dual_graph(X[0], F) if graph is None else graph
    D = np.zeros(graph.n_edges) if D is None else np.asarray(D, dtype=np.float64)
    en = RigidEnergy(X, F, graph, D, **{k: v for k, v in refine_options.items() if k in ("lam", "alpha")}) if energy is None else energy
    n_comp, _ = graph.components()
    if parts is not None:
        if parts < n_comp:
            raise UnreachablePartCount(f"{parts} connected parts cannot be made: the mesh has {n_comp} separate components; nearest reachable: {n_comp}", n_comp)
        if parts > len(F):
            raise UnreachablePartCount(f"{parts} connected parts cannot be made of the {len(F)} faces segmented; nearest reachable: {len(F)}", len(F))

    options = {k: v for k, v in refine_options.items() if k != "max_iterations"}

    def step_refine(lab, iterations=SPLIT_MERGE_STEP_ITERATIONS, changed=None):
        active = None
        if changed is not None:
            # Only the changed parts and their neighbours move after a step: the rest is settled.
            li, lj = lab[graph.pairs[:, 0]], lab[graph.pairs[:, 1]]
            touch = np.isin(li, changed) | np.isin(lj, changed)
            active = np.isin(lab, np.union1d(changed, np.concatenate([li[touch], lj[touch]])))
        return refine(X, F, lab, D=D, graph=graph, energy=en, max_iterations=iterations, active=active, **options).labels

    L = step_refine(L, refine_options.get("max_iterations", REFINE_MAX_ITERATIONS))
    K = int(L.max()) + 1
    history = [(K, _error(en, L))]
    split_cache: dict = {}

    def do_split():
        nonlocal L, K
        s = _best_split(en, L, K, split_cache)
        if s is None:
            return None
        gain, fcs, side = s
        new = L.copy()
        new[fcs[side == 1]] = K
        return gain, new, [int(L[fcs[0]]), K]

    def do_merge():
        pairs, cost = _merge_costs(en, L, K)
        if len(pairs) == 0:
            return None
        p = int(np.argmin(cost))
        a, b = pairs[p]
        new = L.copy()
        new[new == b] = a
        new[new == K - 1] = b  # keep 0..K-2
        return float(cost[p]), new, [int(a)]

    def accept(move):
        nonlocal L, K
        L = step_refine(move[1], changed=move[2])
        K = int(L.max()) + 1
        history.append((K, _error(en, L)))

    if parts is not None:
        # Over-split first, then merge down: the merges then choose among more cuts than the
        # start had (merging down alone keeps the start's cuts, wherever they landed).
        over = max(parts, K) + int(np.ceil(SPLIT_OVERSHOOT * parts))
        while K < over:
            s = do_split()
            if s is None:
                if K < parts:
                    raise UnreachablePartCount(f"{parts} connected parts cannot be made: none of {K} parts splits into two connected patches; nearest reachable: {K}", K)
                break
            accept(s)
        while K > parts:
            accept(do_merge())
        # At K, moves that split one part and merge two others reach what one-way steps cannot.
        swapped = part_swap(en, L, lambda lab, k, cache: _best_split(en, lab, k, cache), lambda lab, k: _merge_costs(en, lab, k),
                            lambda lab, changed: step_refine(lab, 1, changed=changed),
                            score=score if score is not None else (lambda lab: _error(en, lab)))
        if swapped.swaps:
            L = swapped.labels
            history.append((K, _error(en, L)))
    elif max_error is not None:
        while error_scale * history[-1][1] > max_error and (max_parts is None or K < max_parts):
            s = do_split()
            if s is None:
                break
            accept(s)
        while K > n_comp:
            m = do_merge()
            if m is None:
                break
            trial = step_refine(m[1], changed=m[2])
            err = _error(en, trial)
            if error_scale * err > max_error:
                break
            L, K = trial, int(trial.max()) + 1
            history.append((K, err))
    else:
        for _ in range(2 * K):
            m = do_merge()
            if m is not None and m[0] < part_cost and K > n_comp:
                accept(m)
                continue
            s = do_split()
            if s is not None and s[0] > part_cost:
                accept(s)
                continue
            break
    r = refine(X, F, L, D=D, graph=graph, energy=en, **refine_options) if len(history) > 1 else None
    if r is None:
        return PartCount(labels=L, history=history, energy=en.energy(L))
    L = r.labels
    if history[-1][0] != int(L.max()) + 1 or r.moves:
        history.append((int(L.max()) + 1, _error(en, L)))
    log.info("part count: %s", ", ".join(f"K={k} {e:.3f}" for k, e in history))
    return PartCount(labels=L, history=history, energy=float(r.energy[-1]))
