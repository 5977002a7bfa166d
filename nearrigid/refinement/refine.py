"""Global rigid-fit refinement of a segmentation: rigid fits and α-expansion on one energy.

Beyond the paper (whose Sec. 3.2 greedy search decides where cuts land across continuous bends and
never asks whether the parts move rigidly): minimise

``E(L) = sum_f a_f r_f(L_f) + lambda sum_(i,j) l_ij c_ij [L_i != L_j]``

by alternating area-weighted Kabsch fits per part and frame (:mod:`.energy`) with α-expansion
moves (:mod:`.expansion`), every part kept one connected patch.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .. import validate as _validate
from ..paper.dual_graph import DualGraph, dual_graph
from .active_moments import ActiveMoments
from .energy import RigidEnergy
from .expansion import NodeGraph, expansion
from .params import RefineParams, as_refine_params

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Refinement:
    """Result of :func:`refine`.

    Attributes
    ----------
    labels : (m,) int64
        Part of every face, ``0..K-1`` (the input's parts renumbered in order of first appearance),
        each part one connected patch.
    energy : (s,) float64
        ``E`` after every rigid fit: the input labels first, then after each round of expansions.
    R : (K, T, 3, 3) float64
    t : (K, T, 3) float64
        Area-weighted best rigid motion of every part for ``labels``.
    moves : int
        Accepted expansion moves.
    """

    labels: np.ndarray
    energy: np.ndarray
    R: np.ndarray
    t: np.ndarray
    moves: int

    @property
    def n_parts(self) -> int:
        return int(self.labels.max()) + 1


def refine(frames, faces, labels, *, D=None, graph: DualGraph | None = None, refine_params: RefineParams | None = None,
           active=None, energy: RigidEnergy | None = None, progress=None, **overrides) -> Refinement:
    """Move part boundaries to where the parts move most rigidly (a global rigid-fit energy).

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose.
    faces : (m, 3) int64
    labels : (m,) int64
        Starting parts (e.g. :func:`nearrigid.segment`'s), ``0..K-1``.
    D : (E,) float64, optional
        Eq. 4 per dual edge of ``graph``; zeros (a plain length-weighted Potts term) if omitted.
    graph : DualGraph, optional
        :func:`nearrigid.dual_graph` of ``(frames[0], faces)``.
    refine_params : RefineParams, optional
        ``lam`` (the boundary term's weight, :class:`RigidEnergy`), ``deformation_weight`` (of
        ``c_ij``), ``reach`` (how far, as a fraction of ``sqrt(area)``, a part may grow in one
        sweep), ``max_iterations`` (rounds of rigid fits and expansion sweeps) and
        ``max_sweeps`` (sweeps per round); ``part_cost`` is not used here.
    active : (m,) bool, optional
        Faces that may change part (default all); the others keep theirs (a band on a fine mesh).
    energy : RigidEnergy, optional
        Reuse one built for the same mesh (its ``lam`` and ``deformation_weight`` then count).
    progress : callable, optional
        ``progress(i, n)`` with ``n = max_iterations + 1``: after the starting fit, after every
        round, and ``(n, n)`` when the rounds stop early.
    **overrides
        Any :class:`RefineParams` field, e.g. ``refine(X, F, L, max_iterations=1)``.

    Returns
    -------
    Refinement

    Notes
    -----
    Minimises ``E(L) = sum_f a_f r_f(L_f) + lambda sum_(i,j) l_ij c_ij [L_i != L_j]`` (see
    :class:`RigidEnergy` for the normalisation), ``r_f(k)`` the mean over frames and over f's
    vertices of ``||R_k^t x + t_k^t - x^t||^2`` under part ``k``'s area-weighted best rigid motion,
    ``c_ij`` the Eq. 8 capacity made cheap where ``D_ij`` is large. Block coordinate descent: the
    weighted Kabsch fit is the exact minimiser over the motions for fixed labels, each accepted
    α-expansion lowers ``E`` for fixed motions (moves are made connected with
    :func:`nearrigid.merge_islands` first and kept only if ``E`` still falls), so ``E`` never rises
    (with ``active`` all faces). A face may take the labels within ``reach`` of it. No label is
    lost: the part count stays ``K``. Inputs are not modified.
    """
    return _refine(frames, faces, labels, D, graph, as_refine_params(refine_params, **overrides), active, energy, progress, True)


def refined_labels(frames, faces, labels, *, D=None, graph: DualGraph | None = None, refine_params: RefineParams | None = None,
                   active=None, energy: RigidEnergy | None = None, **overrides) -> np.ndarray:
    """``refine(...).labels``, without what only the rest of the result needs.

    The part-count search settles every move by a short refinement and keeps only its labels:
    the fit of the last round's labels (for ``R``, ``t`` and ``energy``) and the energies of the
    history are left out. The rounds, and so the labels, are :func:`refine`'s.
    """
    return _refine(frames, faces, labels, D, graph, as_refine_params(refine_params, **overrides), active, energy, None, False)


def _refine(frames, faces, labels, D, graph, p: RefineParams, active, energy, progress, whole: bool):
    """:func:`refine`'s rounds; with ``whole`` False only the labels (see :func:`refined_labels`)."""
    tick = progress if progress is not None else (lambda i, n: None)
    tick(0, p.max_iterations + 1)
    X, F = _validate.as_mesh_animation(frames, faces)
    L = _validate.as_labels(labels, len(F)).copy()
    K = int(L.max()) + 1
    graph = dual_graph(X[0], F) if graph is None else graph
    D = np.zeros(graph.n_edges) if D is None else np.asarray(D, dtype=np.float64)
    en = RigidEnergy(X, F, graph, D, p.lam, p.deformation_weight) if energy is None else energy
    act = np.ones(len(F), dtype=bool) if active is None else np.asarray(active, dtype=bool)
    step = float(np.median(graph.geod)) if graph.n_edges else 1.0
    rings = int(np.clip(np.ceil(p.reach * np.sqrt(en.total_area) / max(step, np.finfo(np.float64).tiny)), 1, 64))
    history, moves = [], 0
    # The fixed faces keep their labels, so the node graph and their share of the fits are built once.
    ng = NodeGraph(graph, L, act, en.pair_weight) if act.any() else None
    am = ActiveMoments.build(en, L, ng.active_faces, K) if ng is not None else None

    def fit(labels):
        return am.fit(labels[ng.active_faces]) if am is not None else en.fit(labels, K, residuals=True)

    R, t, sq = fit(L)
    if whole:
        history.append(en.data_total(sq) + en.boundary_total(L))
    tick(1, p.max_iterations + 1)
    node_label = ng.node_label.copy() if ng is not None else None
    memo = {}  # the expansions' candidates, carried from round to round
    for it in range(p.max_iterations):
        if ng is None:
            break
        cost = am.costs(R, t) if am is not None else en.face_costs(ng.active_faces, R, t)
        node_label, m = expansion(ng, node_label, cost, K, rings, p.max_sweeps, keep_all=True, memo=memo)
        moves += m
        if m == 0:
            break
        L = node_label[ng.node]
        if not whole and it == p.max_iterations - 1:
            break  # the last round's fit would only give R, t and the energy
        R, t, sq = fit(L)
        if whole:
            history.append(en.data_total(sq) + en.boundary_total(L))
        tick(it + 2, p.max_iterations + 1)
    if not whole:
        return L
    if len(history) < p.max_iterations + 1:
        tick(p.max_iterations + 1, p.max_iterations + 1)
    log.debug("refinement: %d moves, E %s", moves, " -> ".join(f"{e:.4g}" for e in history))
    return Refinement(labels=L, energy=np.asarray(history), R=R, t=t, moves=moves)
