"""The part-count search's moves on the refinement energy: the best split of a part, the cheapest merge of two.

A split fits two rigid motions inside a part (started from halves across its principal axis)
and alternates the fits with a binary graph cut of the same energy; a merge's cost comes from
the union's rigid fit. :class:`Move` is what :func:`nearrigid.refinement.split_merge.split_merge`
makes of either.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .. import validate as _validate
from ..constants import SPLIT_CANDIDATES, SPLIT_ITERATIONS
from ..geometry import fit_weighted_rigid_motions
from ..paper.clustering import merge_islands
from ..paper.dual_graph import DualGraph
from ..rigidity import bbox_diagonal, pair_members, per_mille_rms, rigidity_error, vertex_labels
from .energy import RigidEnergy
from .search_energy import SearchEnergy


@dataclass(frozen=True, eq=False)
class Move:
    """One step of the part-count search, before its settling refinement.

    Attributes
    ----------
    gain : float
        How much the move lowers ``E`` with the motions it was judged by (a merge's is minus its
        cost; the settling refinement lowers ``E`` further).
    labels : (m,) int64
        The labels after the move, ``0..K'-1``.
    changed : list of int
        The parts the move made or grew: the settling refinement moves them and their neighbours.
    """

    gain: float
    labels: np.ndarray
    changed: list


def split_move(en: RigidEnergy, labels, K: int, cache: dict, floor: float = -np.inf) -> Move | None:
    """The best split (:func:`best_split`) as a :class:`Move`: the new half becomes part ``K``."""
    s = best_split(en, labels, K, cache, floor)
    if s is None:
        return None
    gain, faces, side = s
    new = labels.copy()
    new[faces[side == 1]] = K
    return Move(gain=gain, labels=new, changed=[int(labels[faces[0]]), K])


def merge_move(en: RigidEnergy, labels, K: int) -> Move | None:
    """The cheapest merge of two adjacent parts (:func:`merge_costs`) as a :class:`Move`, parts kept ``0..K-2``."""
    pairs, cost = merge_costs(en, labels, K)
    if len(pairs) == 0:
        return None
    p = int(np.argmin(cost))
    a, b = pairs[p]
    new = labels.copy()
    new[new == b] = a
    new[new == K - 1] = b  # keep 0..K-2
    return Move(gain=-float(cost[p]), labels=new, changed=[int(a)])


def part_data(en: RigidEnergy, labels, K):
    _, _, sq = en.fit(labels, K, residuals=True)
    return sq * en.scale / (en.total_area * en.T)


def merge_costs(en: RigidEnergy, labels, K):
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
        if isinstance(en, SearchEnergy):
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
    data = part_data(en, labels, K)
    union = sq * en.scale / (en.total_area * en.T)
    return pairs, union - data[pairs[:, 0]] - data[pairs[:, 1]] - saved


def _halves(area, c) -> np.ndarray:
    """``(s,)`` 0 / 1: the faces (areas ``area``, centroids ``c``) in two halves of equal area across their principal axis.

    The start of a split: a limb splits across its joint.
    """
    mu = (area[:, None] * c).sum(axis=0) / area.sum()
    cov = ((c - mu).T * area) @ (c - mu)
    proj = (c - mu) @ np.linalg.eigh(cov)[1][:, -1]
    o = np.argsort(proj)
    side = np.zeros(len(c), dtype=np.int64)
    side[o[np.searchsorted(np.cumsum(area[o]), 0.5 * area.sum()):]] = 1
    return side


def split_part(en: RigidEnergy, labels, k: int, data_k: float):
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
    area = en.area[faces]
    tri = en.F[faces].ravel()
    side = merge_islands(sub, _halves(area, g.centroids[faces]))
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


def best_split(en, labels, K, cache: dict, floor: float = -np.inf):
    """The best split among the parts with the largest data terms; ``cache`` keeps each part's by its faces.

    A split's gain is at most the part's data term (two fits leave residuals and a cut, both
    ``>= 0``), so, in order of data, a part whose data term is at most the best gain found, or at
    most ``floor`` (the gain a split must exceed to be made), is not tried: the answer is the same.
    """
    data = part_data(en, labels, K)
    order = np.argsort(-data)
    best = None
    for start in range(0, K, SPLIT_CANDIDATES):  # the next candidates only if none of these splits
        for k in order[start:start + SPLIT_CANDIDATES]:
            if data[k] <= floor or (best is not None and data[k] <= best[0]):
                break  # and so are all parts after it
            key = np.flatnonzero(labels == k).tobytes()
            if key not in cache:
                cache[key] = split_part(en, labels, int(k), float(data[k]))
            s = cache[key]
            if s is not None and (best is None or s[0] > best[0]):
                best = s
        if best is not None:
            return best
    return None


def search_error(en, labels) -> float:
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
    sq = en.fit_moments(np.asarray(S @ en.tables.vertex))[2]
    return float(per_mille_rms(sq.sum(), len(use), en.T, diag))
