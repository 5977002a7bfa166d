"""The rigidity error on a fine mesh of labels given on a coarse one, at the coarse mesh's cost per call."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .. import validate as _validate
from ..constants import AREA_TIE_RTOL
from ..paper.dual_graph import DualGraph
from ..rigidity import bbox_diagonal, per_mille_rms, rigidity_error, unit_face_areas, vertex_labels
from .propagated_error import PropagatedError, face_map_weights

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
    labels to every fine face and vertex at every call. The inputs are not modified.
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
    is_shared = np.zeros(n, dtype=bool)
    is_shared[shared] = True
    near = np.flatnonzero(is_shared[F].any(axis=1))
    F_near, map_near, area_near = F[near], face_map[near], area[near]
    # Parts numbered as compact_labels numbers the fine labels (first fine face first): vertex ties go to the lower.
    first_fine = np.full(c, len(F), dtype=np.int64)
    np.minimum.at(first_fine, face_map, np.arange(len(F)))

    def score(coarse_labels) -> float:
        coarse_labels = np.asarray(coarse_labels, dtype=np.int64)
        K = int(coarse_labels.max()) + 1
        first = np.full(K, len(F), dtype=np.int64)
        np.minimum.at(first, coarse_labels, first_fine)
        coarse_labels = np.argsort(np.argsort(first, kind="stable"))[coarse_labels]
        M = np.asarray(sp.csr_matrix((np.ones(c), (coarse_labels, np.arange(c))), shape=(K, c)) @ Mc)
        if len(shared):
            part = vertex_labels(V0, F_near, coarse_labels[map_near], area=area_near)[shared]
            S = sp.csr_matrix((np.ones(len(shared)), (part, np.arange(len(shared)))), shape=(K, len(shared)))
            M += np.asarray(S @ rows) if rows is not None else en.summed_moments(S, vertices=shared)
        sq = en.fit_moments(M)[2]
        return float(per_mille_rms(sq.sum(), used, T, diag))

    return PropagatedError(face_weight=weight, _score=score)
