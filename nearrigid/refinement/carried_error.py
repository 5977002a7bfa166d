"""The rigidity error on a fine mesh of labels given on a coarse one, at the coarse mesh's cost per call."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .. import validate as _validate
from ..constants import AREA_TIE_RTOL, UPDATE_MOMENTS_FRACTION
from ..paper.dual_graph import DualGraph
from ..rigidity import bbox_diagonal, per_mille_rms, rigidity_error, unit_face_areas
from .expansion import row_entries
from .propagated_error import _MAX_UPDATES, _RECENT_SUMS, PropagatedError, face_map_weights

#: Largest table of the shared vertices' moment rows kept (8 bytes each, 400 MB); above it every
#: call sums their moments in one pass over the frames.
_SHARED_VALUES = 50_000_000


def _coarse_shares(F, face_map, area, c: int):
    """Per referenced fine vertex: ``(vertex, its largest coarse face, decided)``.

    A vertex is decided when that coarse face holds more of its incident area than all the
    others together (by more than the tie tolerance): whatever the labels, its part is that
    face's (:func:`nearrigid.vertex_labels`' rule).
    """
    key = F.ravel() * c + np.repeat(face_map, 3)
    u, inv = np.unique(key, return_inverse=True)
    share = np.bincount(inv, weights=np.repeat(area, 3))
    v, cf = u // c, u % c
    order = np.lexsort((-share, v))  # per vertex (u is sorted by vertex), largest share first
    first = order[np.r_[True, v[order][1:] != v[order][:-1]]]
    total = np.add.reduceat(share, np.flatnonzero(np.r_[True, v[1:] != v[:-1]]))
    tol = 4.0 * AREA_TIE_RTOL * max(float(area.max()), np.finfo(np.float64).tiny)
    return v[first], cf[first], 2.0 * share[first] - total > tol


def carried_error(frames, faces, graph: DualGraph, face_map, n_coarse: int | None = None) -> PropagatedError:
    """The rigidity error of coarse labels carried to the fine mesh, each call costing the coarse mesh.

    Parameters
    ----------
    frames : (T, n, 3) float64
    faces : (m, 3) int64
    graph : DualGraph
    face_map : (m,) int64
    n_coarse : int, optional
        As in :func:`nearrigid.propagated_error`: the fine animation, its dual graph, the coarse
        face of every fine face and the coarse face count.

    Returns
    -------
    PropagatedError
        Called with ``coarse_labels (c,) int64``: :func:`nearrigid.rigidity_error` ``.overall``
        of ``compact_labels(coarse_labels[face_map])`` (islands left as they are), the same to
        round-off; ``face_weight`` as in :func:`nearrigid.propagated_error`.

    Notes
    -----
    The Kavan et al. 2010 error: every vertex follows the best rigid motion of the part holding
    most of its incident area (:func:`nearrigid.vertex_labels`). Almost every fine vertex has
    one coarse face holding most of its area (decided), and so the part of that face whatever
    the labels: their moments (``1, p, |p|^2, q_t, |q_t|^2, p q_t^T``) are summed per coarse
    face once, in one pass over the frames, and a call sums ``(c, 5 + 13 T)`` rows by label. The
    few shared vertices (where three coarse faces meet) get their parts from their own faces at
    each call. A call is then one ``(K, c)`` sparse product, the shared vertices and ``K T``
    polar decompositions, however fine the mesh: :func:`nearrigid.propagated_error` carries the
    labels to every fine face and vertex at every call. A search scores labels a few
    boundaries from ones it scored before: from the nearest of those, only the coarse faces and
    shared vertices that changed part are summed and only the parts they touch refitted. The
    inputs are not modified.
    """
    from .energy import RigidEnergy

    X, F = _validate.as_mesh_animation(frames, faces)
    face_map, c, weight = face_map_weights(F, X.shape[1], face_map, n_coarse)
    n, T = X.shape[1], X.shape[0]
    V0 = X[0]
    diag = bbox_diagonal(V0)
    if not 1e-50 < diag < 1e50:  # moments (sums of squares in the input's units) would over- or underflow
        return PropagatedError(face_weight=weight, _score=lambda lab: rigidity_error(X, F, np.asarray(lab)[face_map]).overall)
    en = RigidEnergy(X, F, graph, np.zeros(graph.n_edges))
    area = unit_face_areas(V0, F)
    v, cf, decided = _coarse_shares(F, face_map, area, c)
    used = len(v)
    Mc = en.summed_moments(sp.csr_matrix((np.ones(int(decided.sum())), (cf[decided], v[decided])), shape=(c, n)))
    shared = v[~decided]
    rows = en.vertex_rows(shared) if len(shared) * en.columns.width <= _SHARED_VALUES else None
    # Parts numbered as compact_labels numbers the fine labels (first fine face first): vertex ties go to the lower.
    first_fine = np.full(c, len(F), dtype=np.int64)
    np.minimum.at(first_fine, face_map, np.arange(len(F)))
    parts_of = _SharedParts(F, face_map, area, shared, c)
    sums = _CarriedSums(en, Mc, rows, shared)

    def score(coarse_labels) -> float:
        coarse_labels = np.array(coarse_labels, dtype=np.int64)  # a copy: the recent sums keep it
        K = int(coarse_labels.max()) + 1
        first = np.full(K, len(F), dtype=np.int64)
        np.minimum.at(first, coarse_labels, first_fine)
        rank = np.argsort(np.argsort(first, kind="stable"))  # compact_labels' numbering of the fine labels
        part = parts_of(coarse_labels, rank)
        return float(per_mille_rms(sums(coarse_labels, part, K), used, T, diag))

    return PropagatedError(face_weight=weight, _score=score)


class _SharedParts:
    """``self(labels (c,), rank (K,)) -> (s,)``: every shared vertex's part (:func:`nearrigid.vertex_labels`' rule) in ``labels``' numbering.

    ``rank`` is the fine numbering of the parts (ties go to its lower part). Per shared vertex
    the area of its fine faces is summed per coarse face once; a call sums those per part. From
    the nearest recent call only the vertices next to a coarse face that changed part, or tied
    there, are decided again: the others' areas per part, and so their parts, are the same.
    """

    def __init__(self, F, face_map, area, shared, c: int):
        n_shared = len(shared)
        pos = np.full(int(F.max()) + 1 if F.size else 0, -1, dtype=np.int64)
        pos[shared] = np.arange(n_shared)
        at = pos[F.ravel()]
        keep = at >= 0
        key, inv = np.unique(at[keep] * c + np.repeat(face_map, 3)[keep], return_inverse=True)
        self.vertex, self.coarse = key // c, key % c
        self.area = np.bincount(inv, weights=np.repeat(area, 3)[keep])
        self.start = np.searchsorted(self.vertex, np.arange(n_shared + 1))
        # Coarse face -> its shared vertices, for the vertices a changed face can move.
        order = np.argsort(self.coarse, kind="stable")
        self.around_vertex = self.vertex[order]
        self.around_start = np.searchsorted(self.coarse[order], np.arange(c + 1))
        top = float(area[np.flatnonzero(keep) // 3].max()) if keep.any() else 0.0
        self.quantum = top * AREA_TIE_RTOL if top > 0 else 1.0
        self.recent: list = []

    def _decide(self, labels, rank, verts):
        """Parts (in ``labels``' numbering) of shared vertices ``verts`` and whether each was a tie."""
        if len(verts) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool)
        n = self.start[verts + 1] - self.start[verts]
        idx = row_entries(self.start, verts, n)
        v, part = np.repeat(np.arange(len(verts)), n), labels[self.coarse[idx]]
        K = len(rank)
        key, inv = np.unique(v * K + rank[part], return_inverse=True)
        pa = np.round(np.bincount(inv, weights=self.area[idx]) / self.quantum)
        pv, pl = key // K, key % K
        order = np.lexsort((pl, -pa, pv))  # per vertex: largest area first, then lowest fine part
        head = np.r_[True, pv[order][1:] != pv[order][:-1]]
        first = order[head]
        nxt = np.flatnonzero(head) + 1  # each vertex's second largest, if it has one
        runner = np.r_[~head[1:], False][nxt - 1]
        tie = np.zeros(len(verts), dtype=bool)
        tie[runner] = pa[order[nxt[runner]]] == pa[first[runner]]
        return np.argsort(rank)[pl[first]], tie

    def __call__(self, labels, rank) -> np.ndarray:
        n_shared = len(self.start) - 1
        base = min(self.recent, key=lambda r: int(np.count_nonzero(labels != r[0]))) if self.recent else None
        if base is None or len(base[1]) == 0:
            part, tie = self._decide(labels, rank, np.arange(n_shared))
        else:
            lb, pb, tb = base
            moved = np.flatnonzero(labels != lb)
            near = self.around_vertex[row_entries(self.around_start, moved)]
            # The union by marks on the shared vertices (union1d's sort costs more): the same sorted vertices.
            mark = tb.copy()
            mark[near] = True
            verts = np.flatnonzero(mark)
            part, tie = pb.copy(), tb.copy()
            part[verts], tie[verts] = self._decide(labels, rank, verts)
        self.recent.append((labels, part, tie))
        del self.recent[:-_RECENT_SUMS]
        return part


def change_matrix(moved, to, fro, n_parts: int, n_rows: int) -> sp.csr_matrix:
    """``(n_parts, n_rows)`` CSR: ``+1`` at ``(to, moved)``, ``-1`` at ``(fro, moved)``, the rows that changed part.

    ``moved (d,)`` are increasing rows, ``to`` and ``fro (d,)`` their new and old parts
    (different). Built in scipy's canonical order (by part, then by row) from its arrays: the
    same matrix as from ``(data, (rows, cols))``, and so the same products bit for bit, without
    that form's conversion and checks.
    """
    d = len(moved)
    part = np.concatenate([to, fro])
    col = np.concatenate([moved, moved])
    order = np.lexsort((col, part))
    indptr = np.zeros(n_parts + 1, dtype=np.int32)
    np.cumsum(np.bincount(part, minlength=n_parts), out=indptr[1:])
    return sp.csr_matrix((np.where(order < d, 1.0, -1.0), col[order].astype(np.int32), indptr), shape=(n_parts, n_rows))


def moved_row_sums(table, moved, to, fro, n_parts: int) -> np.ndarray:
    """``(n_parts, w)``: the rows of ``table (r, w)`` that changed part (:func:`change_matrix`), added to their new part and taken from their old."""
    return np.asarray(change_matrix(moved, to, fro, n_parts, len(table)) @ table)


class _CarriedSums:
    """``self(labels (c,), part (s,), K) -> float``: the summed Kabsch residuals of the parts, updated from recent calls.

    A part's moments are its decided coarse faces' rows of ``Mc`` plus its shared vertices' rows
    (``part`` gives each shared vertex's part in the numbering of ``labels``). A search scores
    trials a few boundaries away from labels it scored before: the nearest of the recent sums
    plus the rows that changed part, and only the parts whose rows changed refitted (``K T``
    polar decompositions become a few ``T``); a bounded chain of updates keeps the round-off at
    a few ulps.
    """

    def __init__(self, en, Mc, rows, shared):
        self.en, self.Mc, self.rows, self.shared = en, Mc, rows, shared
        self.recent: list = []

    def _full(self, labels, part, K):
        c = len(labels)
        M = np.asarray(sp.csr_matrix((np.ones(c), (labels, np.arange(c))), shape=(K, c)) @ self.Mc)
        if len(part):
            S = sp.csr_matrix((np.ones(len(part)), (part, np.arange(len(part)))), shape=(K, len(part)))
            M += np.asarray(S @ self.rows) if self.rows is not None else self.en.summed_moments(S, vertices=self.shared)
        return M, self.en.fit_moments(M)[2]

    def _update(self, base, labels, part, K):
        """``(M, sq)`` from ``base = (labels, part, M, sq, depth)``, or None if too much changed."""
        lb, pb, Mb, sqb, depth = base
        d, e = np.flatnonzero(labels != lb), np.flatnonzero(part != pb)
        if depth >= _MAX_UPDATES or len(d) > UPDATE_MOMENTS_FRACTION * len(labels):
            return None
        K_all = max(K, len(Mb))
        M = np.zeros((K_all, Mb.shape[1]))
        M[:len(Mb)] = Mb
        for moved, to, fro, table in ((d, labels, lb, self.Mc), (e, part, pb, self.rows)):
            if len(moved) == 0:
                continue
            # The rows that changed part: added to their new part, taken from their old.
            if table is not None:
                M += moved_row_sums(table, moved, to[moved], fro[moved], K_all)
            else:
                change = change_matrix(np.arange(len(moved)), to[moved], fro[moved], K_all, len(moved))
                M += self.en.summed_moments(change, vertices=self.shared[moved])
        touched = np.unique(np.concatenate([labels[d], lb[d], part[e], pb[e], np.arange(len(Mb), K_all)]))
        touched = touched[touched < K]
        # The weight column counts vertices (exact in floating point): a part left without any is
        # exactly empty, not the round-off of the subtractions.
        M[touched[M[touched, self.en.columns.weight] < 0.5]] = 0.0
        sq = np.zeros(K)
        keep = min(K, len(sqb))
        sq[:keep] = sqb[:keep]
        if len(touched):
            sq[touched] = self.en.fit_moments(M[touched])[2]
        return M[:K], sq, depth + 1

    def __call__(self, labels, part, K: int) -> float:
        out = None
        if self.recent:
            base = min(self.recent, key=lambda r: int(np.count_nonzero(labels != r[0])) + int(np.count_nonzero(part != r[1])))
            out = self._update(base, labels, part, K)
        if out is None:
            out = (*self._full(labels, part, K), 0)
        M, sq, depth = out
        self.recent.append((labels, part, M, sq, depth))
        del self.recent[:-_RECENT_SUMS]
        return float(sq.sum())
