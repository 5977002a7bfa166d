"""Sec. 3.4 min-cut boundary smoothing, measured against the known joints of synthetic parts."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from nearrigid import dual_graph, segment
from nearrigid.segment import SegmentParams
from nearrigid.synthetic import articulated_animation


def _boundary(anim, labels):
    """Cut length, known joint length and the mean distance of cut edges to the known joints."""
    g = dual_graph(anim.frames[0], anim.faces)
    i, j = g.pairs.T
    cut = labels[i] != labels[j]
    true = anim.face_parts[i] != anim.face_parts[j]
    mid = 0.5 * (g.centroids[i] + g.centroids[j])
    d = cKDTree(mid[true]).query(mid[cut])[0]
    return g.edge_length[cut].sum(), g.edge_length[true].sum(), d.mean(), g.edge_length.mean()


@pytest.mark.parametrize("shape, blend", [("chain", 0.0), ("chain", 0.15), ("two_bone", 0.15)])
def test_smoothing_straightens_the_cut_onto_the_joint_rings(shape, blend):
    """Measured (12 frames, 3000 faces): cut length 4.07 smoothed vs 5.16-5.55 unsmoothed on the
    chain (known joints 5.75), 1.50 vs 1.73-2.01 on two_bone (2.16). The smoothed cut lies 0.47
    mean edge lengths from the known joints on average; the unsmoothed one 0.23-0.37: smoothing
    trades a little placement for a straight boundary, so placement alone is not asserted to
    improve.
    """
    anim = articulated_animation(shape, n_frames=12, target_faces=3000, blend=blend, n_bones=4)
    smooth = segment(anim.frames, anim.faces, SegmentParams(smooth=True))
    rough = segment(anim.frames, anim.faces, SegmentParams(smooth=False))
    assert smooth.labels.max() == rough.labels.max() == anim.face_parts.max()
    cut_s, joint, dist_s, edge = _boundary(anim, smooth.labels)
    cut_r, _, _, _ = _boundary(anim, rough.labels)
    # Smoothed: one straight ring per joint, much shorter than the known joints' staircase (face
    # parts are the majority of voxel-surface vertex parts) and within half an edge of it.
    assert cut_s <= 0.8 * joint
    assert dist_s <= 0.6 * edge
    # Unsmoothed: the clustering's ragged boundary is measurably longer.
    assert cut_r >= 1.1 * cut_s


def _chain_cut(cap):
    from nearrigid.boundary import _min_cut

    n = len(cap) + 1
    a = np.arange(n - 1)
    return _min_cut(n, a, a + 1, np.asarray(cap, dtype=np.float64), 0, n - 1)


def test_min_cut_of_a_chain_is_its_weakest_edge_at_any_capacity_scale():
    # Capacities are rescaled to integers before scipy's maximum_flow: the largest one maps to
    # MAXFLOW_CAPACITY_SCALE, whatever the units.
    for s in (1e-6, 1.0, 1e6):
        np.testing.assert_array_equal(_chain_cut(s * np.array([3.0, 2.0, 1.0])), [True, True, True, False])
        np.testing.assert_array_equal(_chain_cut(s * np.array([1.0, 2.0, 3.0])), [True, False, False, False])


def test_min_cut_keeps_capacities_that_round_to_zero_cheapest():
    # 2.5e-5 of the largest rounds to 2 units, 1e-9 to 0, kept at 1 (not 0: an edge must stay an edge).
    np.testing.assert_array_equal(_chain_cut([1.0, 2.5e-5, 1e-9]), [True, True, True, False])
