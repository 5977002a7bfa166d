"""Part counts on the refinement's energy: split the part whose split lowers it most, merge the pair that raises it least."""

from __future__ import annotations

import functools
import logging
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .. import validate as _validate
from ..paper.clustering import merge_islands
from ..constants import (REFINE_MAX_ITERATIONS, SPLIT_CANDIDATES, SPLIT_ITERATIONS, SPLIT_MERGE_PART_COST, SPLIT_MERGE_STEP_ITERATIONS,
                        SPLIT_OVERSHOOT, UPDATE_MOMENTS_FRACTION)
from ..paper.dual_graph import DualGraph, dual_graph
from .part_swap import part_swap
from .refine import RigidEnergy, refine
from ..rigidity import bbox_diagonal, fit_weighted_rigid_motions, pair_members, per_mille_rms, rigidity_error, vertex_labels, vertex_shares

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


#: Labellings whose fits :class:`_SearchEnergy` remembers (the search returns to the last few).
_REMEMBERED_FITS = 8
#: Bytes of single parts' fits it remembers by their moments (about 10 kB each at 50 frames).
_REMEMBERED_PART_BYTES = 16_000_000


class _SearchEnergy(RigidEnergy):
    """:class:`RigidEnergy` that remembers its fits: the search asks for the same ones again and again.

    A step's refinement ends with a fit of its labels, which the merge costs, the split order and
    the next step ask for again; successive labellings differ in a few boundary faces, so a new
    labelling's part moments are the last fully summed ones plus the rows of the faces that
    changed part (moments add), and most parts keep their moments exactly, so their rigid fits
    (``K T`` polar decompositions, the search's largest single cost) are looked up by the moments
    themselves. Results are the same fits to round-off.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._fits: OrderedDict = OrderedDict()
        self._parts: OrderedDict = OrderedDict()
        self._max_parts = max(64, _REMEMBERED_PART_BYTES // (8 * (5 + 13 * self.T + 12 * self.T + 1)))
        self._base = None

    def fit_moments(self, M):
        """:meth:`RigidEnergy.fit_moments`, each row's fit remembered by the row's bytes."""
        M = np.ascontiguousarray(M)
        if len(M) == 0:
            return super().fit_moments(M)
        keys = [row.tobytes() for row in M]
        new = [i for i, key in enumerate(keys) if key not in self._parts]
        if new:
            R, t, sq = super().fit_moments(M[new])
            for j, i in enumerate(new):
                self._parts[keys[i]] = (R[j], t[j], sq[j])
        out = [self._parts[key] for key in keys]
        for key in keys:
            self._parts.move_to_end(key)
        while len(self._parts) > self._max_parts:
            self._parts.popitem(last=False)
        return np.stack([o[0] for o in out]), np.stack([o[1] for o in out]), np.array([o[2] for o in out])

    def moments(self, labels, n_parts: int) -> np.ndarray:
        """``(n_parts, 5 + 13 T)`` part moments of ``labels`` (needs :attr:`face_moments`)."""
        FM = self.face_moments
        if self._base is not None:
            base_labels, base = self._base
            moved = np.flatnonzero(labels != base_labels)
            if len(moved) <= UPDATE_MOMENTS_FRACTION * len(labels):
                rows = max(n_parts, len(base))
                sign = np.concatenate([np.ones(len(moved)), -np.ones(len(moved))])
                S = sp.csr_matrix((sign, (np.concatenate([labels[moved], base_labels[moved]]), np.tile(np.arange(len(moved)), 2))),
                                  shape=(rows, len(moved)))
                M = np.zeros((rows, FM.shape[1]))
                M[:len(base)] = base
                M += S @ FM[moved]
                return M[:n_parts]  # parts numbered past n_parts lost all their faces
        M = self.part_moments(np.arange(len(labels)), labels, n_parts)
        self._base = (labels.copy(), M)
        return M

    def fit(self, labels, n_parts: int, residuals: bool = False):
        if self.face_moments is None:
            return super().fit(labels, n_parts, residuals=residuals)
        key = (n_parts, labels.tobytes())
        out = self._fits.get(key)
        if out is None:
            M = self.moments(labels, n_parts)
            out = (M,) + self.fit_moments(M)
            for a in out:
                a.flags.writeable = False  # shared by every caller that asks again
            self._fits[key] = out
            if len(self._fits) > _REMEMBERED_FITS:
                self._fits.popitem(last=False)
        else:
            self._fits.move_to_end(key)
        return out[1:] if residuals else out[1:3]

    def fitted_moments(self, labels, n_parts: int) -> np.ndarray:
        """The part moments behind :meth:`fit` of ``labels`` (fitting them if not yet done)."""
        self.fit(labels, n_parts)
        return self._fits[(n_parts, labels.tobytes())][0]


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
        if isinstance(en, _SearchEnergy):
            M, sq_part = en.fitted_moments(labels, K), en.fit(labels, K, residuals=True)[2]
        else:
            M = en.part_moments(np.arange(len(labels)), labels, K)
            sq_part = en.fit_moments(M)[2]
        sq = en.fit_moments(M[pairs[:, 0]] + M[pairs[:, 1]])[2]
        norm = en.scale / (en.total_area * en.T)
        return pairs, (sq - sq_part[pairs[:, 0]] - sq_part[pairs[:, 1]]) * norm - saved
    pair_of, face_of = pair_members(labels, pairs, K)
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


def _best_split(en, labels, K, cache: dict, floor: float = -np.inf):
    """The best split among the parts with the largest data terms; ``cache`` keeps each part's by its faces.

    A split's gain is at most the part's data term (two fits leave residuals and a cut, both
    ``>= 0``), so, in order of data, a part whose data term is at most the best gain found, or at
    most ``floor`` (the gain a split must exceed to be made), is not tried: the answer is the same.
    """
    data = _part_data(en, labels, K)
    order = np.argsort(-data)
    best = None
    for start in range(0, K, SPLIT_CANDIDATES):  # the next candidates only if none of these splits
        for k in order[start:start + SPLIT_CANDIDATES]:
            if data[k] <= floor or (best is not None and data[k] <= best[0]):
                break  # and so are all parts after it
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
    diag = bbox_diagonal(V0)
    # Moments are sums of squares in the input's units; rigidity_error works in the unit frame,
    # so far from unit scale (where those sums would over- or underflow) it is the safe path.
    if en.face_moments is None or not 1e-50 < diag < 1e50:
        return rigidity_error(en.X, en.F, labels).overall
    vp = vertex_labels(V0, en.F, labels)
    use = np.flatnonzero(vp >= 0)
    S = sp.csr_matrix((np.ones(len(use)), (vp[use], use)), shape=(int(labels.max()) + 1, en.X.shape[1]))
    sq = en.fit_moments(np.asarray(S @ en.vertex_moments))[2]
    return float(per_mille_rms(sq.sum(), len(use), en.T, diag))


def _swap_energy(en: RigidEnergy, D, weight, refine_options) -> "_SearchEnergy":
    """``en`` with every face's data weighed by ``weight`` (default its share of the vertices), scaled to the same total."""
    import dataclasses

    w = vertex_shares(en.F, en.X.shape[1]) if weight is None else np.asarray(weight, dtype=np.float64)
    if w.shape != (len(en.F),) or not np.all(np.isfinite(w)) or w.min() < 0 or w.sum() <= 0:
        raise _validate.InputError(f"swap_weight: expected ({len(en.F)},) non-negative finite weights, not all zero")
    graph = dataclasses.replace(en.graph, face_area=w * (en.total_area / w.sum()))
    return _SearchEnergy(en.X, en.F, graph, D, **{k: v for k, v in refine_options.items() if k in ("lam", "alpha")})


def _one_blas_thread(search):
    """Run ``search`` with one BLAS thread, the caller's count restored on return.

    Every product in the search is small (a coarse mesh's moment table times K columns): a second
    BLAS thread saves little on a quiet machine and, on a loaded one, its busy-wait after every
    call takes the CPU the search needs (half the search's wall time on a shared 2-core machine).
    """

    @functools.wraps(search)
    def run(*args, **kwargs):
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="blas"):
            return search(*args, **kwargs)

    return run


@_one_blas_thread
def split_merge(frames, faces, labels, *, parts: int | None = None, max_error: float | None = None,
                part_cost: float = SPLIT_MERGE_PART_COST, D=None, graph: DualGraph | None = None,
                energy: RigidEnergy | None = None, error_scale: float = 1.0, max_parts: int | None = None,
                score=None, swap_weight=None, **refine_options) -> PartCount:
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
        As in :func:`nearrigid.refinement.refine.refine`.
    error_scale : float
        ``max_error`` is compared with ``error_scale`` times the error here (a coarse mesh's
        error against the original's).
    max_parts : int, optional
        With ``max_error``: split no further than this many parts (the error may then stay
        above ``max_error``; the history shows it).
    score : callable, optional
        With ``parts``: ``score(labels) -> float``; a fixed-K swap (:func:`nearrigid.part_swap`)
        is kept if it lowers this, whatever ``E`` does (default: the rigidity error on
        this mesh; a coarse mesh's caller can give the original mesh's,
        :func:`nearrigid.propagated_error`).
    swap_weight : (m,) float64, optional
        With ``parts``: what each face weighs in the swaps' data term instead of its area
        (default: its share of this mesh's vertices, which the rigidity error counts; a coarse
        mesh's caller can give the original mesh's vertices per coarse face).
    **refine_options
        Passed on to :func:`nearrigid.refinement.refine.refine` (``lam``, ``alpha``, ...).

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
    step is followed by a short :func:`nearrigid.refinement.refine.refine`; with ``parts``, once K is
    reached, :func:`nearrigid.part_swap` moves cuts at that K; the result gets a full refinement.
    """
    X, F = _validate.as_mesh_animation(frames, faces)
    L = _validate.as_labels(labels, len(F)).copy()
    graph = dual_graph(X[0], F) if graph is None else graph
    D = np.zeros(graph.n_edges) if D is None else np.asarray(D, dtype=np.float64)
    en = _SearchEnergy(X, F, graph, D, **{k: v for k, v in refine_options.items() if k in ("lam", "alpha")}) if energy is None else energy
    n_comp, _ = graph.components()
    if parts is not None:
        if parts < n_comp:
            raise UnreachablePartCount(f"{parts} connected parts cannot be made: the mesh has {n_comp} separate components; nearest reachable: {n_comp}", n_comp)
        if parts > len(F):
            raise UnreachablePartCount(f"{parts} connected parts cannot be made of the {len(F)} faces segmented; nearest reachable: {len(F)}", len(F))

    options = {k: v for k, v in refine_options.items() if k != "max_iterations"}

    def step_refine(lab, iterations=SPLIT_MERGE_STEP_ITERATIONS, changed=None, energy=en):
        active = None
        if changed is not None:
            # Only the changed parts and their neighbours move after a step: the rest is settled.
            li, lj = lab[graph.pairs[:, 0]], lab[graph.pairs[:, 1]]
            touch = np.isin(li, changed) | np.isin(lj, changed)
            active = np.isin(lab, np.union1d(changed, np.concatenate([li[touch], lj[touch]])))
        return refine(X, F, lab, D=D, graph=graph, energy=energy, max_iterations=iterations, active=active, **options).labels

    L = step_refine(L, refine_options.get("max_iterations", REFINE_MAX_ITERATIONS))
    K = int(L.max()) + 1
    history = [(K, _error(en, L))]
    split_cache: dict = {}

    def do_split(floor=-np.inf):
        nonlocal L, K
        s = _best_split(en, L, K, split_cache, floor)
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
        # At K, moves that split one part and merge two others reach what one-way steps cannot;
        # their data term counts vertices as the error that scores them does.
        ew = _swap_energy(en, D, swap_weight, refine_options)
        swapped = part_swap(ew, L, lambda lab, k, cache: _best_split(ew, lab, k, cache), lambda lab, k: _merge_costs(ew, lab, k),
                            lambda lab, changed: step_refine(lab, 1, changed=changed, energy=ew),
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
            s = do_split(part_cost)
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
