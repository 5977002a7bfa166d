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
import pytest
import scipy.sparse as sp

from nearrigid.constants import STOP_PATIENCE
from nearrigid.paper.dual_graph import dual_graph
from nearrigid.paper.features import extract_features
from helpers import grid



def _case():
    # Columns 0-9: patch L1; 10: wall; 11-24: pocket field (pockets at odd-offset cells); 25: wall;
    # 26-35: patch L2. Rows 0-13, walls on rows 0 and 13 around the pocket field.
    V, F, cx, cy = grid(36, 14)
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

    from nearrigid.paper.features import _thickness

    V, F, cx, cy = grid(8, 8)
    graph = dual_graph(V, F)
    block = np.flatnonzero((cx >= 2) & (cx < 5) & (cy >= 1) & (cy < 4))  # 3 x 3 unit cells
    np.testing.assert_allclose(_thickness(graph, block), 9.0 / 12.0, rtol=1e-12)
    strip = np.flatnonzero(cx == 0)  # 1 x 8 on the border: only 8 inner edges bound it
    np.testing.assert_allclose(_thickness(graph, strip), 8.0 / 8.0, rtol=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no division by a zero length: nothing bounds the whole mesh
        assert _thickness(graph, np.arange(len(F))) == np.inf


# --- Sec. 3.2 step 3: the harmonic influence region ---------------------------------------------

def _reference_field(V, F, solve, p, A_faces):
    """Harmonic field of Sec. 3.2 step 3 by a direct solve: the cotangent Laplacian of the faces
    ``solve`` (igl.cotmatrix), 1 on the vertices of ``p``, 0 on the other vertices of ``A_faces``."""
    import igl
    from scipy.sparse.linalg import spsolve

    L = igl.cotmatrix(V, F[solve]).tocsr()
    one = np.unique(F[p])
    zero = np.setdiff1d(np.unique(F[A_faces]), one)
    known = np.concatenate([one, zero])
    values = np.zeros(len(V))
    values[one] = 1.0
    unknown = np.setdiff1d(np.unique(F[solve]), known)
    values[unknown] = spsolve(L[unknown][:, unknown].tocsc(), -(L[unknown][:, known] @ values[known]))
    return values


def _reference_region(V, F, values, free, p):
    from nearrigid.constants import HARMONIC_KEEP

    return np.union1d(free[values[F[free]].mean(axis=1) > HARMONIC_KEEP], [p])


def _region(V, F, comp, p, in_A, usable=None):
    from nearrigid.paper.features import influence_region

    usable = np.ones(len(F), dtype=bool) if usable is None else usable
    region = influence_region(V, F, comp, p, in_A, usable)
    assert len(np.unique(region)) == len(region)  # every face once
    return np.sort(region)


def test_influence_region_is_the_harmonic_field_above_the_threshold_walled_in_by_A(caplog):
    V, F, cx, cy = grid(20, 3)
    in_A = cx == 10  # a deformable wall across the strip
    p = int(np.flatnonzero((cx == 3) & (cy == 1))[0])
    with caplog.at_level("WARNING", logger="nearrigid.paper.features"):
        region = _region(V, F, np.arange(len(F)), p, in_A)
    assert not caplog.records  # a clean mesh: the field is finite, nothing to report
    free = np.flatnonzero(~in_A)
    expected = _reference_region(V, F, _reference_field(V, F, np.arange(len(F)), p, np.flatnonzero(in_A)), free, p)
    np.testing.assert_array_equal(region, expected)
    # Beyond the wall the field is 0: the region stays on p's side, short of the wall.
    assert cx[region].max() < 10 and p in region


@pytest.mark.parametrize("a_at_start", [True, False])
def test_influence_region_with_a_single_deformable_face(a_at_start):
    """One face of A at one end of a long strip, ``p`` at the other: the free faces next to A
    have a field below the threshold and stay out of the region."""
    V, F, cx, cy = grid(40, 1)
    a_face = 0 if a_at_start else int(np.flatnonzero(cx == 39)[0])
    p = int(np.flatnonzero(cx == (39 if a_at_start else 0))[-1])
    in_A = np.zeros(len(F), dtype=bool)
    in_A[a_face] = True
    region = _region(V, F, np.arange(len(F)), p, in_A)
    free = np.flatnonzero(~in_A)
    expected = _reference_region(V, F, _reference_field(V, F, np.arange(len(F)), p, [a_face]), free, p)
    np.testing.assert_array_equal(region, expected)
    assert len(expected) < len(free)


def test_influence_region_without_a_deformable_face_is_the_whole_free_component():
    V, F, cx, cy = grid(8, 2)
    comp = np.flatnonzero(cx < 5)  # the faces the caller hands over: A elsewhere does not count
    in_A = cx >= 6
    np.testing.assert_array_equal(_region(V, F, comp, int(comp[3]), in_A), comp)


def _with_sliver(V, F):
    """The grid plus one zero-area face on three collinear vertices of its own, far away."""
    far = V[:, 0].max() + 10.0
    V2 = np.vstack([V, [[far, 0, 0], [far + 1, 0, 0], [far + 2, 0, 0]]])
    F2 = np.vstack([F, [[len(V), len(V) + 1, len(V) + 2]]])
    usable = np.ones(len(F2), dtype=bool)
    usable[-1] = False  # degenerate: the harmonic solve leaves it out
    return V2, F2, usable


def test_influence_region_bounded_only_by_unsolvable_faces_is_everything_free():
    """A's only face is degenerate, outside the solve: nothing holds the field at 0, it is 1."""
    V, F, cx, cy = grid(8, 2)
    V, F, usable = _with_sliver(V, F)
    in_A = np.zeros(len(F), dtype=bool)
    in_A[-1] = True
    region = _region(V, F, np.arange(len(F)), 5, in_A, usable)
    np.testing.assert_array_equal(region, np.arange(len(F) - 1))


def test_a_degenerate_feature_face_off_the_solve_is_its_own_region():
    """``p`` itself is degenerate, with vertices of its own: no vertex holds 1, the field is 0."""
    V, F, cx, cy = grid(8, 2)
    V, F, usable = _with_sliver(V, F)
    in_A = np.zeros(len(F), dtype=bool)
    in_A[np.flatnonzero(cx[: len(cx)] == 7)] = True
    region = _region(V, F, np.arange(len(F)), len(F) - 1, in_A, usable)
    np.testing.assert_array_equal(region, [len(F) - 1])


def test_non_finite_harmonic_values_count_as_zero_and_are_reported(monkeypatch, caplog):
    import igl

    V, F, cx, cy = grid(20, 3)
    in_A = cx == 19
    p = int(np.flatnonzero((cx == 3) & (cy == 1))[0])
    clean = _reference_field(V, F, np.arange(len(F)), p, np.flatnonzero(in_A))
    lost = np.unique(F[(cx >= 8) & (cx <= 10)])  # vertices the solver "failed" on
    harmonic = igl.harmonic

    def failing(Vs, Fs, b, bc, k):
        h = harmonic(Vs, Fs, b, bc, k)
        h[lost] = np.nan  # the whole grid is solved: local vertex numbers are the global ones
        return h

    monkeypatch.setattr(igl, "harmonic", failing)
    with caplog.at_level("WARNING", logger="nearrigid.paper.features"):
        region = _region(V, F, np.arange(len(F)), p, in_A)
    assert any("not finite" in r.getMessage() for r in caplog.records)
    clean[lost] = 0.0
    expected = _reference_region(V, F, clean, np.flatnonzero(~in_A), p)
    np.testing.assert_array_equal(region, expected)
    assert np.any((cx[region] > 10))  # faces past the lost ones still hold the field


def _attach_sliver(V, F, at):
    """Append a zero-area face on vertex ``at`` and two collinear vertices of its own."""
    x = V[at] + [-1.0, -1.0, 0.0]
    V2 = np.vstack([V, x, 2 * x - V[at]])
    F2 = np.vstack([F, [[at, len(V), len(V) + 1]]])
    return V2, F2


def test_a_degenerate_face_inside_the_mesh_is_left_out_of_the_solve(caplog):
    V, F, cx, cy = grid(20, 3)
    in_A = np.append(cx == 10, False)
    corner = (V[:, 0] == 4) & (V[:, 1] == 1)
    V, F = _attach_sliver(V, F, int(np.flatnonzero(corner)[0]))  # a sliver hanging off the free side
    usable = np.ones(len(F), dtype=bool)
    usable[-1] = False
    p = int(np.flatnonzero((cx == 3) & (cy == 1))[0])
    with caplog.at_level("WARNING", logger="nearrigid.paper.features"):
        region = _region(V, F, np.arange(len(F)), p, in_A, usable)
    assert not caplog.records
    solve = np.flatnonzero(usable)
    values = _reference_field(V, F, solve, p, np.flatnonzero(in_A))
    np.testing.assert_array_equal(region, _reference_region(V, F, values, np.flatnonzero(~in_A), p))


def test_a_degenerate_feature_face_holds_the_field_at_its_one_solvable_vertex():
    """``p`` a sliver sharing only vertex 0 with the mesh: the field is 1 there, 0 on the wall."""
    V, F, cx, cy = grid(20, 3)
    V, F = _attach_sliver(V, F, 0)
    in_A = np.append(cx == 10, False)
    usable = np.ones(len(F), dtype=bool)
    usable[-1] = False
    p = len(F) - 1
    region = _region(V, F, np.arange(len(F)), p, in_A, usable)
    values = _reference_field(V, F, np.flatnonzero(usable), p, np.flatnonzero(in_A))
    expected = _reference_region(V, F, values, np.flatnonzero(~in_A), p)
    np.testing.assert_array_equal(region, expected)
    assert 1 < len(expected) and cx[expected[:-1]].max() < 10


@pytest.mark.parametrize("first_corner", [True, False])
def test_a_single_vertex_held_at_zero_keeps_the_faces_around_it_out(first_corner):
    """A's only face is a sliver hanging off a corner of a long strip, ``p`` at the other end:
    one vertex at 0 (the first vertex of the mesh, or the last)."""
    V, F, cx, cy = grid(150, 1)
    n_strip = len(F)
    V, F = _attach_sliver(V, F, 0 if first_corner else len(V) - 1)
    in_A = np.zeros(len(F), dtype=bool)
    in_A[-1] = True
    usable = ~in_A
    p = n_strip - 1 if first_corner else 1
    region = _region(V, F, np.arange(len(F)), p, in_A, usable)
    values = _reference_field(V, F, np.flatnonzero(usable), p, [len(F) - 1])
    expected = _reference_region(V, F, values, np.flatnonzero(~in_A), p)
    np.testing.assert_array_equal(region, expected)
    assert len(expected) < len(F) - 1


def test_without_a_solvable_zero_every_free_piece_is_in_the_region():
    """A is one sliver off the solve; the component also holds a second, separate piece: the
    field is 1 on all of it (no solve, which would have no value to anchor that piece to)."""
    V, F, cx, cy = grid(8, 2)
    V, F, usable = _with_sliver(V, F)
    Vb, Fb, _, _ = grid(3, 1)
    F = np.vstack([F, Fb + len(V)])
    V = np.vstack([V, Vb + [0.0, 50.0, 0.0]])
    usable = np.append(usable, np.ones(len(Fb), dtype=bool))
    in_A = ~usable
    region = _region(V, F, np.arange(len(F)), 5, in_A, usable)
    np.testing.assert_array_equal(region, np.flatnonzero(usable))


# --- Sec. 3.2 steps 2-4 on hand-made grids --------------------------------------------------------

def _rz(degrees):
    a = np.deg2rad(degrees)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def _motion(n_faces, groups, T=3):
    """(T, m, 3, 3) gradients: identity, and ``groups`` ``{faces: degrees}`` turning about z by
    ``degrees * t / (T - 1)`` in frame ``t``."""
    M = np.broadcast_to(np.eye(3), (T, n_faces, 3, 3)).copy()
    for faces, degrees in groups:
        for t in range(T):
            M[t, faces] = _rz(degrees * t / (T - 1))
    return M


def _features(V, F, graph, A, M, stop_area, W_weight=None, gamma=0.1, **kw):
    """extract_features with the deformable set A exactly (D = 10 on dual edges inside A)."""
    i, j = graph.pairs.T
    D = np.where(A[i] & A[j], 10.0, 0.0)
    W = graph.matrix(np.ones(graph.n_edges) if W_weight is None else W_weight)
    return extract_features(V, F, graph, sp.csr_matrix(W), D, 1.0, M, epsilon=1.0, gamma=gamma,
                            stop_area=stop_area, max_features=kw.pop("max_features", 256),
                            usable=np.ones(len(F), dtype=bool), **kw)


def _three_strips(V=None):
    """Three rigid 10 x 4 patches side by side, split by deformable walls one cell wide."""
    V, F, cx, cy = grid(32, 4)
    A = (cx == 10) | (cx == 21)
    patches = [np.flatnonzero(cx < 10), np.flatnonzero((cx > 10) & (cx < 21)), np.flatnonzero(cx > 21)]
    return V, F, cx, A, patches


@pytest.mark.parametrize("degrees, expected_parts", [((0, 0, 0), [0, 0, 0]), ((0, 90, 0), [0, 1, 0]),
                                                     ((0, 90, 92), [0, 1, 1]), ((90, 92, 0), [0, 0, 1]),
                                                     ((45, 90, 0), [0, 1, 2])])
def test_regions_turning_alike_share_a_partition(degrees, expected_parts):
    """Step 4: a region joins the partition whose average rotation is within gamma, else starts
    the next one (numbered 0, 1, 2, ... in order of discovery)."""
    V, F, cx, A, patches = _three_strips()
    M = _motion(len(F), [(pf, d) for pf, d in zip(patches, degrees)])
    graph = dual_graph(V, F)
    feats = _features(V, F, graph, A, M, stop_area=0.05, extend_into_A=False)
    assert len(feats.faces) == 3
    owner = [next(k for k, pf in enumerate(patches) if f in pf) for f in feats.faces]
    parts = dict(zip(owner, feats.part))
    # Partitions are numbered by discovery: relabel the expected ones the same way.
    first_seen = {}
    for k in owner:
        first_seen.setdefault(expected_parts[k], len(first_seen))
    assert [parts[k] for k in range(3)] == [first_seen[e] for e in expected_parts]
    for k, f in zip(owner, feats.region_area):
        np.testing.assert_allclose(f, graph.face_area[patches[k]].sum())


def test_every_mesh_component_gets_a_feature_face_farthest_from_A():
    """Components too small for the search get one feature after it: the face farthest (Eq. 5
    path) from A on it, or, where A does not reach, its first face."""
    V, F, cx, A, patches = _three_strips()
    strips = []
    for k in range(2):  # two 4 x 1 strips far away, each far below stop_area
        Vs, Fs, sx, _ = grid(4, 1)
        strips.append((len(F) + np.arange(len(Fs)), sx))
        F = np.vstack([F, Fs + len(V)])
        V = np.vstack([V, Vs + [0.0, 20.0 + 10.0 * k, 0.0]])
    A = np.concatenate([A, strips[0][1] == 0, np.zeros(len(strips[1][0]), dtype=bool)])
    graph = dual_graph(V, F)
    M = _motion(len(F), [(patches[1], 90.0)])
    feats = _features(V, F, graph, A, M, stop_area=0.05, extend_into_A=False)
    assert len(feats.faces) == 5
    first, second = strips[0][0], strips[1][0]
    # Strip 0: A is its first cell; the farthest face is the last cell's far triangle.
    i, j = graph.pairs.T
    dist = scipy_dijkstra(graph.matrix(np.ones(graph.n_edges)), np.flatnonzero(A[first]) + first[0])
    np.testing.assert_array_equal(feats.faces[3:], [first[np.argmax(dist[first])], second[0]])
    assert np.max(dist[first]) == 6  # dual-edge hops along the strip: a unique farthest face
    # Both turn like the first patch (identity): they join its partition; their region is the face.
    np.testing.assert_array_equal(feats.part[3:], [feats.part[0]] * 2)
    np.testing.assert_allclose(feats.region_area[3:], graph.face_area[feats.faces[3:]])


def scipy_dijkstra(W, sources):
    from scipy.sparse.csgraph import dijkstra

    return dijkstra(W, directed=False, indices=sources, min_only=True)


def test_the_search_stops_at_max_features_and_reports_each_feature():
    V, F, cx, A, patches = _three_strips()
    M = _motion(len(F), [(patches[1], 90.0)])
    graph = dual_graph(V, F)
    calls = []
    feats = _features(V, F, graph, A, M, stop_area=0.05, extend_into_A=False, max_features=2,
                      progress=lambda i, n: calls.append((i, n)))
    assert len(feats.faces) == 2
    assert calls == [(1, 2), (2, 2)]


def _pocket_field(n_noisy, rigid_first=False):
    """The stop-rule grid with ``n_noisy`` pockets whose two triangles turn apart (each region is
    one triangle, below stop_area) and, with ``rigid_first``, one more pocket turning as a whole
    (a region of stop_area) that the search reaches before them; other pockets are walled up."""
    V, F, graph, W, D, M, left, right, pocket = _case()
    cells = np.unique(np.flatnonzero(pocket) % (len(F) // 2))  # one index per pocket cell
    keep = cells[: n_noisy + rigid_first]
    pocket = np.isin(np.arange(len(F)) % (len(F) // 2), keep)
    A = ~(left | right | pocket)
    i, j = graph.pairs.T
    weight = np.where(pocket[i] | pocket[j], 100.0, 1.0)
    if rigid_first:
        first = np.isin(np.arange(len(F)) % (len(F) // 2), keep[:1])
        weight = np.where(first[i] | first[j], 200.0, weight)
    # The first triangle of a noisy pocket cell turns by 120 degrees, its twin stays.
    M = M.copy()
    M[:, keep[rigid_first:]] = np.stack([_rz(0.0), _rz(60.0), _rz(120.0)])[:, None]
    return V, F, graph, A, M, weight, left, right, pocket


@pytest.mark.parametrize("n_noisy, rigid_first, expected", [(STOP_PATIENCE - 1, False, 2), (STOP_PATIENCE, False, 0),
                                                           (STOP_PATIENCE - 1, True, 3)])
def test_the_search_gives_up_after_stop_patience_small_regions_in_a_row(n_noisy, rigid_first, expected):
    """Sec. 3.2's stop: after STOP_PATIENCE regions below stop_area in a row (a large region
    resets the count) the search ends; the two large patches are only reached after them."""
    V, F, graph, A, M, weight, left, right, pocket = _pocket_field(n_noisy, rigid_first)
    one_pocket = 2 * graph.face_area.mean()
    stop_area = 0.9 * one_pocket / graph.face_area.sum()  # a pocket is large enough, a triangle is not
    feats = _features(V, F, graph, A, M, stop_area, W_weight=weight, extend_into_A=False)
    found = feats.faces
    if expected == 0:
        # Nothing found: the mesh (one component) gets its single fallback feature.
        assert len(found) == 1
    else:
        assert len(found) == expected and left[found].sum() == 1 and right[found].sum() == 1
        assert pocket[found].sum() == (1 if rigid_first else 0)


def test_deformable_faces_are_those_of_dual_edges_strictly_over_epsilon():
    from nearrigid.paper.features import deformable_faces

    V, F, cx, cy = grid(4, 1)
    graph = dual_graph(V, F)
    D = np.zeros(graph.n_edges)
    D[0], D[1] = 3.0, 2.0  # at D_scale 0.5: 6 over epsilon 4, then 4: not over it
    A = deformable_faces(graph, D, epsilon=4.0, D_scale=0.5)
    np.testing.assert_array_equal(np.flatnonzero(A), np.unique(graph.pairs[0]))


def test_large_free_faces_measure_each_patch_by_area():
    from nearrigid.paper.features import _large_free_faces

    patch = np.array([0, 0, 0, 0, 1, 1, -1, 2])
    area = np.array([0.5, 0.5, 0.5, 0.5, 2.0, 1.0, 9.0, 3.0])  # patch areas 2, 3, 3 (7 faces blocked)
    np.testing.assert_array_equal(_large_free_faces(patch, area, 3.0), [0, 0, 0, 0, 1, 1, 0, 1])
    assert not _large_free_faces(np.full(3, -1), np.ones(3), 1.0).any()


def test_free_patch_is_the_patch_of_p_and_its_blocked_ring():
    from nearrigid.paper.features import _free_components, _free_patch

    V, F, cx, cy = grid(12, 3)
    graph = dual_graph(V, F)
    adjacency = graph.matrix(1.0)
    blocked = (cx == 4) | (cx == 8)
    patch = _free_components(adjacency, blocked)
    assert len(np.unique(patch[~blocked])) == 3 and np.all(patch[blocked] == -1)
    p = int(np.flatnonzero(cx == 6)[0])
    mine = patch == patch[p]
    ring = np.zeros(len(F), dtype=bool)
    i, j = graph.pairs.T
    ring[i[mine[j] & ~mine[i]]] = True
    ring[j[mine[i] & ~mine[j]]] = True
    got = _free_patch(adjacency, patch, p)
    np.testing.assert_array_equal(got, np.flatnonzero(mine | ring))
    assert set(cx[got]) == {4, 5, 6, 7, 8}


def test_the_first_region_is_the_harmonic_region_of_the_face_farthest_from_A():
    """A long strip deformable at one end: the first feature is the far end's face and its region
    the faces where the harmonic field (1 there, 0 on A) exceeds the threshold, short of A."""
    V, F, cx, cy = grid(150, 1)
    A = cx >= 148
    graph = dual_graph(V, F)
    M = _motion(len(F), [])
    feats = _features(V, F, graph, A, M, stop_area=0.05, extend_into_A=False)
    p = feats.faces[0]
    assert cx[p] == 0
    values = _reference_field(V, F, np.arange(len(F)), p, np.flatnonzero(A))
    region = _reference_region(V, F, values, np.flatnonzero(~A), p)
    assert len(region) < np.count_nonzero(~A)  # the threshold, not A, ends it
    np.testing.assert_allclose(feats.region_area[0], graph.face_area[region].sum(), rtol=1e-12)


def test_by_default_a_second_pass_finds_a_part_that_deforms_everywhere_but_no_joint_band():
    """A rigid patch whose every dual edge is deformable (all in A, like a lion's tail) gets a
    feature only from the second pass, which runs unless ``extend_into_A=False``; the wide
    deformable wall beside it, as large as stop_area but thin (a joint band), gets none."""
    V, F, cx, cy = grid(33, 12)
    patches = [np.flatnonzero(cx < 10), np.flatnonzero((cx > 10) & (cx < 21)), np.flatnonzero(cx > 22)]
    wall = (cx == 21) | (cx == 22)
    A = (cx == 10) | wall | (cx > 22)
    M = _motion(len(F), [(patches[1], 90.0), (patches[2], 45.0)])
    graph = dual_graph(V, F)
    stop_area = 0.02
    s = stop_area * graph.face_area.sum()
    assert graph.face_area[wall].sum() > s  # large enough to be searched, thin: a band
    first = _features(V, F, graph, A, M, stop_area, extend_into_A=False)
    both = _features(V, F, graph, A, M, stop_area)
    assert not np.isin(first.faces, patches[2]).any() and len(first.faces) == 2
    # The second pass keeps the first pass's features and adds the one patch no region covered.
    np.testing.assert_array_equal(both.faces[:2], first.faces)
    assert len(both.faces) == 3 and np.isin(both.faces[2], patches[2])
    np.testing.assert_allclose(both.region_area[2], graph.face_area[patches[2]].sum())


@pytest.mark.parametrize("core_radius", [0.5, 0.9])
def test_a_region_keeps_the_faces_turning_with_the_mean_of_the_core_around_p_not_with_p(core_radius):
    """_moving_with: the reference rotation is the mean over the faces within ``core_radius`` of
    ``p`` (a noisy ``p`` alone does not set it); faces within gamma of it are kept, connected to
    ``p``, and ``p`` itself always."""
    from nearrigid.paper.features import _moving_with

    V, F, cx, cy = grid(12, 1)  # triangle k and 12 + k make cell k
    graph = dual_graph(V, F)
    p = 3  # cell 3's first triangle; its twin is 0.47 away, cell 4's triangles 0.75 and 1.0
    degrees = np.where(cx >= 4, 60.0, 0.0)
    degrees[p] = 30.0
    rot = np.stack([np.broadcast_to(np.eye(3), (len(F), 3, 3)), np.stack([_rz(d) for d in degrees])], axis=1)
    rot = rot.reshape(len(F), 18)
    keep = _moving_with(graph, graph.matrix(1.0), np.arange(len(F)), p, rot, 0.25, core_radius)
    # Core {p, twin} (radius 0.5) turns by about 15 degrees: the still cells 0-3 stay, the
    # 60-degree cells go; a core reaching cell 4 (0.9) turns by about 30: nothing is near it.
    expected = np.flatnonzero(cx <= 3) if core_radius == 0.5 else [p]
    np.testing.assert_array_equal(np.sort(keep), expected)
    assert keep[0] == p


def test_a_component_a_does_not_reach_gets_its_lowest_numbered_face_in_any_face_order():
    """Every face of a component without A is equally far from A: the tie goes to its lowest
    face number, however the components' faces are interleaved in the face list."""
    V, F, cx, A, patches = _three_strips()
    Vs, Fs, _, _ = grid(4, 1)  # far below stop_area: no region of its own in the search
    F = np.vstack([F, Fs + len(V)])
    V = np.vstack([V, Vs + [0.0, 20.0, 0.0]])
    A = np.concatenate([A, np.zeros(len(Fs), dtype=bool)])
    strip = np.arange(len(F)) >= len(F) - len(Fs)
    perm = np.random.default_rng(3).permutation(len(F))  # new face k is old face perm[k]
    F, A, strip = F[perm], A[perm], strip[perm]
    graph = dual_graph(V, F)
    M = _motion(len(F), [(np.flatnonzero(np.isin(perm, patches[1])), 90.0)])
    feats = _features(V, F, graph, A, M, stop_area=0.05, extend_into_A=False)
    on_strip = [f for f in feats.faces if strip[f]]
    assert on_strip == [np.flatnonzero(strip)[0]]


def _two_faces_three_apart(q_turn):
    """Faces p = 0 (still) and q = 1 (turned by the exact matrix ``q_turn``) sharing an edge, their
    centroids (2, 0, 0) and (5, 0, 0) exactly 3 apart; one frame."""
    V = np.array([[0.0, 0, 0], [3, 3, 0], [3, -3, 0], [9, 0, 0]])
    F = np.array([[0, 1, 2], [1, 2, 3]])
    graph = dual_graph(V, F)
    np.testing.assert_array_equal(graph.centroids[:, 0], [2.0, 5.0])
    rot = np.stack([np.eye(3), q_turn]).reshape(2, 9)
    return graph, rot


_QUARTER_TURN = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])


@pytest.mark.parametrize("core_radius, kept", [(3.0, [0, 1]), (np.nextafter(3.0, 0.0), [0])])
def test_a_face_exactly_core_radius_from_p_is_in_the_core(core_radius, kept):
    """_moving_with's core is the faces at or within ``core_radius`` of p. With q in it the
    reference rotation turns half-way to q and q (about 27 degrees off) stays within gamma = 2;
    with p alone q is a quarter turn away (distance 4) and is dropped."""
    from nearrigid.paper.features import _moving_with

    graph, rot = _two_faces_three_apart(_QUARTER_TURN)
    keep = _moving_with(graph, graph.matrix(1.0), np.arange(2), 0, rot, 2.0, core_radius)
    np.testing.assert_array_equal(np.sort(keep), kept)


@pytest.mark.parametrize("gamma, kept", [(4.0, [0, 1]), (np.nextafter(4.0, 0.0), [0])])
def test_a_face_exactly_gamma_from_the_reference_rotation_is_kept(gamma, kept):
    """_moving_with keeps the faces at or within gamma: q, a quarter turn from p's rotation (the
    core is p alone), is at squared Frobenius distance 6 - 2 tr(R) = 4 to the last bit."""
    from nearrigid.paper.features import _moving_with

    graph, rot = _two_faces_three_apart(_QUARTER_TURN)
    keep = _moving_with(graph, graph.matrix(1.0), np.arange(2), 0, rot, gamma, 1.0)
    np.testing.assert_array_equal(np.sort(keep), kept)


@pytest.mark.parametrize("up", [False, True])
def test_a_face_whose_harmonic_value_equals_the_threshold_is_left_out(monkeypatch, up):
    """The region is the faces whose mean value *exceeds* HARMONIC_KEEP: a face whose three
    vertices hold 0.01 (mean 0.01 to the last bit) is out, one ulp more and it is in. The solver
    is replaced by a field chosen per vertex (1 up to x = 5, ``c`` on x = 6 and 7, 0 beyond)."""
    import igl

    from nearrigid.constants import HARMONIC_KEEP

    c = np.nextafter(HARMONIC_KEEP, 1.0) if up else HARMONIC_KEEP
    assert (np.array([[c, c, c]]).mean(axis=1)[0] > HARMONIC_KEEP) == up
    V, F, cx, cy = grid(20, 3)
    in_A = cx == 19
    p = int(np.flatnonzero((cx == 3) & (cy == 1))[0])

    def chosen(Vs, Fs, b, bc, k):
        x = Vs[:, 0]
        return np.where(x <= 5, 1.0, np.where(x <= 7, c, 0.0))[:, None]

    monkeypatch.setattr(igl, "harmonic", chosen)
    region = _region(V, F, np.arange(len(F)), p, in_A)
    expected = np.flatnonzero(cx <= (6 if up else 5))
    np.testing.assert_array_equal(region, expected)


def test_a_region_exactly_stop_area_and_exactly_band_thick_is_a_part():
    """The stop test and the band test are strict: a region of exactly ``stop_area`` of the total
    area is not small, one exactly ``BAND_THICKNESS * sqrt(stop_area * area)`` thick is not a band.
    Two rigid 14 x 4 patches around a deformable 4 x 4 wall (total area 128, stop_area 1/8:
    the radius is 4 and the band bound 2 exactly); the second pass finds the wall, area 16 over a
    boundary of length 8: thickness 2. One ulp more of stop_area and it is both."""
    from nearrigid.constants import BAND_THICKNESS

    V, F, cx, cy = grid(32, 4)
    wall = (cx >= 14) & (cx < 18)
    graph = dual_graph(V, F)
    M = _motion(len(F), [])
    stop_area = 0.125
    assert BAND_THICKNESS * np.sqrt(stop_area * graph.face_area.sum()) == 2.0
    feats = _features(V, F, graph, wall, M, stop_area=stop_area)
    assert len(feats.faces) == 3 and wall[feats.faces[2]]
    np.testing.assert_array_equal(feats.region_area, [56.0, 56.0, 16.0])
    above = _features(V, F, graph, wall, M, stop_area=np.nextafter(stop_area, 1.0))
    assert len(above.faces) == 2 and not wall[above.faces].any()


@pytest.mark.parametrize("below", [False, True])
def test_a_region_exactly_gamma_from_a_partition_joins_it(below):
    """Step 4 merges at or within gamma: the middle patch turns by an exact quarter turn in frames
    1 and 2 (distance ``||I - R||_F^2 = 4`` to the still patches' partition, to the last bit) and
    joins it at gamma = 4; one ulp below 4 it starts a partition of its own."""
    V, F, cx, A, patches = _three_strips()
    M = _motion(len(F), [])
    M[1:, patches[1]] = _QUARTER_TURN
    graph = dual_graph(V, F)
    gamma = np.nextafter(4.0, 0.0) if below else 4.0
    feats = _features(V, F, graph, A, M, stop_area=0.05, gamma=gamma, extend_into_A=False)
    assert len(feats.faces) == 3
    part = {next(k for k, pf in enumerate(patches) if f in pf): q for f, q in zip(feats.faces, feats.part)}
    assert part[0] == part[2] and (part[1] != part[0]) == below
