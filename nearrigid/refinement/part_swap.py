"""Fixed-count local search on the refinement's energy: split one part and merge two others in one move."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .. import validate as _validate
from ..constants import PART_SWAP_MERGES, PART_SWAP_PATIENCE, PART_SWAP_SCREEN, PART_SWAP_TRIALS, REFINE_RTOL
from .energy import RigidEnergy

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PartSwap:
    """Result of :func:`part_swap`.

    Attributes
    ----------
    labels : (m,) int64
        ``0..K-1``, the same ``K`` as the input, every part as connected as ``settle`` leaves it.
    energy : float
        Refinement energy of ``labels`` (every part's best rigid motion fitted).
    swaps : int
        Accepted moves.
    trials : int
        Moves evaluated (each one a split, a merge and a settling refinement).
    """

    labels: np.ndarray
    energy: float
    swaps: int
    trials: int


def _merged(labels, a: int, b: int, last: int) -> np.ndarray:
    """``b`` merged into ``a`` and part ``last`` renumbered ``b``: labels stay ``0..last-1``."""
    out = labels.copy()
    out[out == b] = a
    out[out == last] = b
    return out


def _cut_and_merges(labels, K: int, split, merge_costs):
    """The split part ``k``, the labels ``cut`` with its new patch numbered ``K``, its adjacent pairs, and those pairs' order to try.

    The pairs are ordered by the energy their merge adds, cheapest first; the two halves (whose
    merge undoes the split) are left out.
    """
    _, faces, side = split
    k = int(labels[faces[0]])
    cut = labels.copy()
    cut[faces[side == 1]] = K
    pairs, cost = merge_costs(cut, K + 1)
    halves = np.isin(pairs, (k, K)).all(axis=1)
    return k, cut, pairs, np.flatnonzero(~halves)[np.argsort(cost[~halves], kind="stable")]


def part_swap(energy: RigidEnergy, labels, split: Callable, merge_costs: Callable, settle: Callable, *,
              score: Callable | None = None, max_trials: int = PART_SWAP_TRIALS, merges: int = PART_SWAP_MERGES,
              screen: float = PART_SWAP_SCREEN, patience: int | None = None,
              progress: Callable | None = None) -> PartSwap:
    """Lower the energy at a fixed part count by moves that split one part and merge two others.

    Parameters
    ----------
    energy : RigidEnergy
        The energy on the mesh the labels live on.
    labels : (m,) int64
        ``0..K-1`` connected parts (e.g. :func:`nearrigid.split_merge`'s before its final refinement).
    split : callable
        ``split(labels, K, cache) -> (gain, faces (s,) int64, side (s,) int64) or None``: the best
        two-patch split of one part (``faces`` are that part's, ``side == 1`` the new patch);
        ``cache`` maps a part's ``faces.tobytes()`` to its split, ``None`` meaning "do not split".
    merge_costs : callable
        ``merge_costs(labels, K) -> (pairs (P, 2) int64, cost (P,) float64)``: adjacent part pairs
        and the energy change of merging each.
    settle : callable
        ``settle(labels, changed) -> labels``: a short refinement around the parts ``changed``.
    score : callable, optional
        ``score(labels) -> float``: a move is kept if this falls, whatever ``E`` does (e.g. the
        rigidity error, :func:`nearrigid.rigidity_error`, which counts vertices where ``E``
        integrates area); without it, if ``E`` falls.
    max_trials : int
        Moves evaluated at most (the search's cost bound).
    merges : int
        Cheapest merges tried with each split before that split is given up.
    screen : float
        With ``score``: a move whose score before settling exceeds the current one by more than
        this fraction counts as evaluated and is turned down without settling (the settling
        refinement is most of a move's cost, and a cheap ``score`` makes the check cheap).
    patience : int, optional
        The search ends once this many moves in a row were evaluated and turned down (kept moves
        come in runs; past a long dry spell the rest of the ``max_trials`` bound is mostly spent
        on moves that do not pay). Default: ``PART_SWAP_PATIENCE`` per part, at least two
        splits' ``merges`` (the moves on offer grow with ``K``: a split of each part, ``merges``
        merges each).
    progress : callable, optional
        ``progress(trials, max_trials)`` after every move evaluated.

    Returns
    -------
    PartSwap
        ``energy`` is ``E`` of the result, which rises where ``score`` chose so.

    Notes
    -----
    Greedy splits and merges (:func:`nearrigid.split_merge`) change ``K`` one step at a time and
    stop at ``K``; at a fixed ``K`` the refinement (α-expansion, which moves boundaries locally)
    cannot move a cut from one joint to a far one. A swap does: the part whose split lowers
    ``E`` most (the refinement energy, :class:`nearrigid.RigidEnergy`) is split, then the
    adjacent pair whose merge raises ``E`` least (other than the two new halves) is merged, the
    parts around both settled by ``settle``, and the move kept only if ``score`` falls (the
    user asked for ``K`` parts: the ``K`` that move most rigidly by the figure reported), or,
    without ``score``, if ``E`` with refitted motions falls. The graph cuts of the split and the
    settling still minimise ``E``, so the cuts stay where ``E`` puts them. A split for which none
    of the ``merges`` cheapest merges pays is skipped until the next accepted move, and the next
    best split is tried. The kept figure (``score``, else ``E``) never rises, so the search ends.
    The input is not modified.
    """
    L = _validate.as_labels(labels, len(energy.F)).copy()
    K = int(L.max()) + 1
    E = energy.energy(L, K)
    S = score(L) if score is not None else None
    cache: dict = {}
    skipped: set = set()
    if patience is None:
        patience = max(PART_SWAP_PATIENCE * K, 2 * merges)
    swaps = trials = kept_at = 0  # kept_at: the trial count when the last move was kept

    def spent() -> bool:
        return trials >= max_trials or trials - kept_at >= patience

    while not spent() and K >= 2:
        view = dict(cache)
        view.update(dict.fromkeys(skipped))
        s = split(L, K, view)
        cache.update({k: v for k, v in view.items() if k not in skipped})
        if s is None:
            break
        faces = s[1]
        k, cut, pairs, order = _cut_and_merges(L, K, s, merge_costs)
        accepted = False
        for p in order[:merges]:
            if spent():
                break
            a, b = (int(v) for v in pairs[p])
            merged = _merged(cut, a, b, K)
            trials += 1
            if progress is not None:
                progress(trials, max_trials)
            if score is not None and score(merged) > S * (1.0 + screen):
                continue  # too far above to be settled below S: not worth a settling refinement
            trial = settle(merged, [a, b, k])
            if int(trial.max()) + 1 != K:
                continue
            if score is not None:
                # The asked K parts that move most rigidly: the score alone decides (E still made the move).
                s_trial = score(trial)
                if s_trial >= S - REFINE_RTOL * max(abs(S), 1.0):
                    continue
                L, E, S, accepted = trial, energy.energy(trial, K), s_trial, True
            else:
                value = energy.energy(trial, K)
                if value >= E - REFINE_RTOL * max(abs(E), 1.0):
                    continue
                L, E, accepted = trial, value, True
            swaps += 1
            kept_at = trials
            break
        if accepted:
            skipped.clear()
        else:
            skipped.add(faces.tobytes())
    log.debug("part swap: %d of %d moves kept, E %.6g", swaps, trials, E)
    return PartSwap(labels=L, energy=float(E), swaps=swaps, trials=trials)
