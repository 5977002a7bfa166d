"""The Sec. 3.2 feature search's stop rule, on a hand-made case where it alone decides K.

A flat grid holds two large rigid patches and 42 one-quad pockets, every one walled in by
deformable faces (set A). The Eq. 5 weights make the pockets the faces farthest from A. The rule
(only a face whose free patch could still hold a region of ``stop_area`` is a candidate) skips
the pockets and finds both patches: two feature faces. Without it the search picks the pockets
first, each too small, and gives up after ``STOP_PATIENCE`` of them in a row before reaching
either patch.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from nearrigid.constants import STOP_PATIENCE
from nearrigid.dual_graph import dual_graph
from nearrigid.features import extract_features


def _grid(nx: int, ny: int):
    """``nx x ny`` unit quads, two triangles each; returns V, F and the (x, y) cell of each face."""
    xs, ys = np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), indexing="ij")
    V = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)]).astype(np.float64)
    vid = np.arange(V.shape[0]).reshape(nx + 1, ny + 1)
    cx, cy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    cx, cy = cx.ravel(), cy.ravel()
    a, b, c, d = vid[cx, cy], vid[cx + 1, cy], vid[cx + 1, cy + 1], vid[cx, cy + 1]
    F = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return V, F, np.concatenate([cx, cx]), np.concatenate([cy, cy])


def _case():
    # Columns 0-9: patch L1; 10: wall; 11-24: pocket field (pockets at odd-offset cells); 25: wall;
    # 26-35: patch L2. Rows 0-13, walls on rows 0 and 13 around the pocket field.
    V, F, cx, cy = _grid(36, 14)
    left = cx <= 9
    right = cx >= 26
    field = (cx >= 11) & (cx <= 24)
    pocket = field & ((cx - 11) % 2 == 1) & (cy % 2 == 1) & (cy <= 12)
    A = ~(left | right | pocket)
    graph = dual_graph(V, F)
    i, j = graph.pairs.T
    # D large only between two wall faces, so the deformable set is the walls exactly.
    D = np.where(A[i] & A[j], 10.0, 0.0)
    # Edges touching a pocket are long: the pockets are farther from A than any patch face.
    W = graph.matrix(np.where(pocket[i] | pocket[j], 100.0, 1.0))
    T = 3
    M = np.broadcast_to(np.eye(3), (T, len(F), 3, 3)).copy()
    theta = np.deg2rad([0.0, 40.0, 70.0])
    Rz = np.array([[[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]] for a in theta])
    M[:, right] = Rz[:, None]  # the two patches turn differently: two partitions
    return V, F, graph, W, D, M, left, right, pocket


def _search(V, F, graph, W, D, M, stop_area):
    return extract_features(V, F, graph, sp.csr_matrix(W), D, 1.0, M, epsilon=1.0, gamma=0.1, stop_area=stop_area,
                            max_features=256, usable=np.ones(len(F), dtype=bool), extend_into_A=False)


def test_stop_rule_alone_decides_the_number_of_features():
    V, F, graph, W, D, M, left, right, pocket = _case()
    assert pocket.sum() // 2 > STOP_PATIENCE  # enough pockets to exhaust the patience
    total = graph.face_area.sum()
    assert graph.face_area[left].sum() > 0.05 * total and graph.face_area[pocket][:2].sum() < 0.05 * total
    feats = _search(V, F, graph, W, D, M, stop_area=0.05)
    np.testing.assert_array_equal(feats.deformable, ~(left | right | pocket))
    # One feature in each large patch, none in a pocket; two partitions (they turn differently).
    assert len(feats.faces) == 2
    assert left[feats.faces].sum() == 1 and right[feats.faces].sum() == 1
    assert len(np.unique(feats.part)) == 2
    np.testing.assert_allclose(np.sort(feats.region_area), np.sort([graph.face_area[left].sum(),
                                                                    graph.face_area[right].sum()]), rtol=0.35)


def test_pockets_become_features_once_stop_area_admits_them():
    """The same case with a stop area below one pocket: the rule lets every pocket in."""
    V, F, graph, W, D, M, left, right, pocket = _case()
    one_pocket = 2 * graph.face_area.mean() / graph.face_area.sum()
    feats = _search(V, F, graph, W, D, M, stop_area=0.9 * one_pocket)
    assert len(feats.faces) == 2 + pocket.sum() // 2
    assert pocket[feats.faces].sum() == pocket.sum() // 2


def test_thickness_is_area_over_boundary_length():
    import warnings

    from nearrigid.features import _thickness

    V, F, cx, cy = _grid(8, 8)
    graph = dual_graph(V, F)
    block = np.flatnonzero((cx >= 2) & (cx < 5) & (cy >= 1) & (cy < 4))  # 3 x 3 unit cells
    np.testing.assert_allclose(_thickness(graph, block), 9.0 / 12.0, rtol=1e-12)
    strip = np.flatnonzero(cx == 0)  # 1 x 8 on the border: only 8 inner edges bound it
    np.testing.assert_allclose(_thickness(graph, strip), 8.0 / 8.0, rtol=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no division by a zero length: nothing bounds the whole mesh
        assert _thickness(graph, np.arange(len(F))) == np.inf
