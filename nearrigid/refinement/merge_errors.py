"""The rigidity error after merging each pair of adjacent parts, for every pair at once."""

from __future__ import annotations

import numpy as np

from .. import validate as _validate
from ..geometry import fit_weighted_rigid_motions
from ..rigidity import bbox_diagonal, pair_members, per_mille_rms, vertex_labels
from ..unit_frame import unit_frame


def merge_errors(frames, faces, labels, pairs):
    """Rigidity error of ``labels`` with each listed pair of parts made one part.

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose.
    faces : (m, 3) int64
    labels : (m,) int64
        Part of every face, ``0..K-1``, every part used (the numbers ``pairs`` refer to).
    pairs : (P, 2) int64
        Parts to merge, one pair at a time (e.g. the parts that share an edge).

    Returns
    -------
    errors : (P,) float64
        :func:`nearrigid.rigidity_error` ``.overall`` of the labels with ``pairs[p]`` merged.
    current : float
        The same figure of ``labels`` as they are.

    Notes
    -----
    The Kavan et al. 2010 form of :func:`nearrigid.rigidity_error`: ``1000 sqrt(S / (3 n T)) / d``
    with ``S`` the summed squared residuals of every vertex under its part's best rigid motion.
    A merge changes ``S`` by the union's residual minus its two parts', so all pairs cost one
    Kabsch fit per pair and frame on the two parts' vertices (:func:`fit_weighted_rigid_motions`,
    moments only), not one error per merged labelling. Every vertex keeps the part
    :func:`nearrigid.vertex_labels` gives it before the merge, a vertex of either part going to
    the union; exact unless a vertex where three or more parts meet would change its majority
    part because of the merge (then its residual is counted in another part: a difference of
    one vertex's residual in the sum, measured below 1e-3 of the error on horse-gallop).
    """
    X, F = _validate.as_mesh_animation(frames, faces)
    lab = _validate.as_part_labels(labels, len(F))
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    K = int(lab.max()) + 1
    if len(pairs) and (pairs.min() < 0 or pairs.max() >= K):
        raise _validate.InputError(f"pairs: expected parts in 0..{K - 1}")
    X = unit_frame(X[0]).to_unit(X)  # sums of squared coordinates: no overflow at any scale
    T = X.shape[0]
    vp = vertex_labels(X[0], F, lab)
    use = np.flatnonzero(vp >= 0)
    part = vp[use]
    _, _, sq = fit_weighted_rigid_motions(X, part, use, np.ones(len(use)), K, residuals=True)
    diag = bbox_diagonal(X[0])

    def error(total):
        return per_mille_rms(np.maximum(total, 0.0), len(use), T, diag)

    if len(pairs) == 0:
        return np.zeros(0), float(error(sq.sum()))
    pair_of, local = pair_members(part, pairs, K)
    vertex_of = use[local]
    _, _, union = fit_weighted_rigid_motions(X, pair_of, vertex_of, np.ones(len(pair_of)), len(pairs), residuals=True)
    same = pairs[:, 0] == pairs[:, 1]
    change = np.where(same, 0.0, union - sq[pairs[:, 0]] - sq[pairs[:, 1]])
    return error(sq.sum() + change), float(error(sq.sum()))
