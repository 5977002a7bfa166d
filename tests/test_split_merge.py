"""The split/merge search's shortcuts give what the plain computations give (nearrigid.split_merge)."""


import numpy as np
import pytest

import nearrigid
from nearrigid.constants import SPLIT_CANDIDATES, SPLIT_MERGE_STEP_ITERATIONS
from nearrigid.refinement import moves
from nearrigid.refinement.energy import RigidEnergy
from nearrigid.refinement.params import RefineParams
from nearrigid.refinement.search_energy import SearchEnergy
from nearrigid.validate import as_labels
from helpers import grid_paired, turning
from nearrigid.refinement import split_merge as sm
from nearrigid.refinement import energy as energy_module


@pytest.fixture(scope="module")
def quadruped():
    # Blended seams: parts that are not exactly rigid, so every fit has residuals to get wrong.
    return nearrigid.articulated_animation(target_faces=1500, n_frames=10, seed=5, blend=0.15)


@pytest.fixture(scope="module")
def energies(quadruped):
    X, F = quadruped.frames, quadruped.faces
    g = nearrigid.dual_graph(X[0], F)
    D = np.random.default_rng(1).gamma(1.0, 1.0, g.n_edges)
    return g, SearchEnergy(X, F, g, D), RigidEnergy(X, F, g, D)


def _labellings(g, labels):
    """A walk like the search's: boundary faces move, two parts merge (renumbered), one part splits."""
    rng = np.random.default_rng(2)
    out = [labels]
    L = labels.copy()
    for _ in range(3):
        cross = np.flatnonzero(L[g.pairs[:, 0]] != L[g.pairs[:, 1]])
        p = g.pairs[rng.choice(cross, size=min(25, len(cross)), replace=False)]
        L = L.copy()
        L[p[:, 0]] = L[p[:, 1]]
        out.append(L)
    K = int(L.max()) + 1
    merged = np.where(L == K - 1, 0, L)
    out.append(merged)
    split = merged.copy()
    big = np.bincount(merged).argmax()
    faces = np.flatnonzero(merged == big)
    split[faces[: len(faces) // 2]] = int(merged.max()) + 1
    out.append(split)
    out.append(labels)  # back to the start: remembered
    return out


def test_search_energy_fits_equal_direct_fits(quadruped, energies):
    g, fast, plain = energies
    for L in _labellings(g, quadruped.face_parts):
        K = int(L.max()) + 1
        R, t, sq = fast.fit(L, K, residuals=True)
        R0, t0, sq0 = plain.fit(L, K, residuals=True)
        np.testing.assert_allclose(R, R0, rtol=0, atol=1e-10)
        np.testing.assert_allclose(t, t0, rtol=0, atol=1e-10)
        np.testing.assert_allclose(sq, sq0, rtol=1e-8, atol=1e-12 * sq0.max())
        np.testing.assert_allclose(fast.energy(L), plain.energy(L), rtol=1e-9)
    assert not fast.fit(L, K)[0].flags.writeable  # remembered results are shared: nobody may change them


def test_moments_are_updated_from_the_changed_faces(quadruped, energies):
    g, _, plain = energies
    X, F = quadruped.frames, quadruped.faces
    en = SearchEnergy(X, F, g, np.zeros(g.n_edges))
    walk = _labellings(g, quadruped.face_parts)
    K = int(walk[0].max()) + 1
    en.moments(walk[0], K)
    base = en._base[0]
    M = en.moments(walk[2], K)  # 50 boundary faces moved: an update of the first sum, not a new sum
    assert en._base[0] is base
    np.testing.assert_allclose(M, plain.part_moments(np.arange(len(F)), walk[2], K), rtol=1e-10, atol=1e-13)


def test_merge_costs_equal_with_and_without_the_shortcuts(quadruped, energies):
    _, fast, plain = energies
    L = quadruped.face_parts
    K = int(L.max()) + 1
    pairs, cost = moves.merge_costs(fast, L, K)
    pairs0, cost0 = moves.merge_costs(plain, L, K)
    np.testing.assert_array_equal(pairs, pairs0)
    np.testing.assert_allclose(cost, cost0, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("group", [1, 2])
@pytest.mark.parametrize("floor", [-np.inf, 0.05, 0.5])
def test_pruned_split_search_finds_the_exhaustive_best(quadruped, energies, group, floor):
    _, en, _ = energies
    # group 1: the true parts (the best split is not the largest part's); group 2: pairs of parts
    # merged, so one split gains more than any other part's data term and the rest are skipped.
    L = nearrigid.validate.compact_labels(quadruped.face_parts // group)
    K = int(L.max()) + 1
    data = moves.part_data(en, L, K)
    order = np.argsort(-data)[:SPLIT_CANDIDATES]
    splits = [s for s in (moves.split_part(en, L, int(k), float(data[k])) for k in order) if s is not None]
    best = max(splits, key=lambda s: s[0])
    cache = {}
    got = moves.best_split(en, L, K, cache, floor)
    if best[0] > floor:
        assert got is not None and got[0] == best[0]
        np.testing.assert_array_equal(got[1], best[1])
        np.testing.assert_array_equal(got[2], best[2])
    else:
        assert got is None or got[0] <= floor  # rejected either way
    if group == 2 and floor == -np.inf:
        assert len(cache) == 1  # the bound skipped every part that could not win
    if group == 1 and floor == 0.5:
        assert len(cache) == int(np.sum(data > floor))  # parts whose split could not be made are not tried


def test_search_runs_on_one_blas_thread_and_restores_it(quadruped, monkeypatch):
    from threadpoolctl import threadpool_info

    def blas_threads():
        return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]

    before = blas_threads()
    seen = []
    inner = sm.refine

    def spy(*args, **kwargs):
        seen.append(blas_threads())
        return inner(*args, **kwargs)

    monkeypatch.setattr(sm, "refine", spy)
    X, F = quadruped.frames, quadruped.faces
    res = sm.split_merge(X, F, quadruped.face_parts, parts=int(quadruped.face_parts.max()))
    assert res.n_parts == int(quadruped.face_parts.max())
    assert seen and all(all(n == 1 for n in s) for s in seen)
    assert blas_threads() == before


@pytest.mark.parametrize("scale", [1.0, 1e-60, 1e60])
def test_search_error_is_the_reports_rigidity_error(quadruped, scale):
    # The history the report plots comes from the search's moment shortcut (near unit scale) or
    # from rigidity_error itself (where squared moments would leave float64): both must be the
    # report's figure, for labels whose numbering has gaps, and with a first frame whose bounding
    # box differs from the later ones' (the diagonal is the reference pose's).
    X = quadruped.frames * scale
    X = np.concatenate([X[:1], X[1:] * 1.25])  # later frames stretched: not piecewise rigid, and a larger box
    F = quadruped.faces
    g = nearrigid.dual_graph(X[0], F)
    en = SearchEnergy(X, F, g, np.zeros(g.n_edges))
    labels = 2 * quadruped.face_parts  # parts 0, 2, 4, ...: compacted the way rigidity_error numbers them
    want = nearrigid.rigidity_error(X, F, labels).overall
    assert want > 1.0  # the stretch leaves a residual to get right
    np.testing.assert_allclose(moves.search_error(en, labels), want, rtol=1e-9)


@pytest.fixture(scope="module")
def off_centre():
    # Part 0 is bone 0 and the near quarter of bone 1: its area midpoint, where a split starts, is
    # far from the joint (x = 0). Part 1 (x > 0.25, a bar 0.75 long) moves rigidly with bone 1.
    anim = nearrigid.two_bone_bend(n_frames=8, target_faces=1500, angle_deg=80.0)
    X, F = anim.frames, anim.faces
    g = nearrigid.dual_graph(X[0], F)
    labels = (X[0][F].mean(axis=1)[:, 0] > 0.25).astype(np.int64)
    D = np.random.default_rng(1).gamma(1.0, 1.0, g.n_edges)
    return anim, g, D, labels


def _split_and_drop(anim, g, D, labels, k, table, monkeypatch):
    """``_split`` of part ``k`` on the moment table or the direct fits, and E(labels) - E(labels with the split) from scratch."""
    X, F = anim.frames, anim.faces
    if not table:
        monkeypatch.setattr(energy_module, "_MOMENT_VALUES", 0)
    en = SearchEnergy(X, F, g, D)
    assert (en.face_moments is not None) == table
    K = int(labels.max()) + 1
    s = moves.split_part(en, labels, k, float(moves.part_data(en, labels, K)[k]))
    assert s is not None
    gain, faces, side = s
    np.testing.assert_array_equal(faces, np.flatnonzero(labels == k))
    split = labels.copy()
    split[faces[side == 1]] = K
    assert g.label_components(split)[0] == K + 1  # two connected patches
    plain = RigidEnergy(X, F, g, D)
    return gain, faces, side, plain.energy(labels) - plain.energy(split)


@pytest.mark.parametrize("table", [True, False])
def test_split_of_a_two_motion_part_lands_on_the_joint_and_gains_the_energy_drop(off_centre, monkeypatch, table):
    anim, g, D, labels = off_centre
    gain, faces, side, drop = _split_and_drop(anim, g, D, labels, 0, table, monkeypatch)
    truth, area = anim.face_parts[faces], g.face_area[faces]
    agree = max(area[side == truth].sum(), area[side != truth].sum()) / area.sum()
    assert agree > 0.97  # the start's halves agree on 0.7: the fits and cuts moved the split to the joint
    np.testing.assert_allclose(gain, drop, rtol=1e-9)
    assert gain > 0.9 * moves.part_data(RigidEnergy(anim.frames, anim.faces, g, D), labels, 2)[0]  # two motions fit it


@pytest.mark.parametrize("table", [True, False])
def test_split_of_a_rigid_part_keeps_the_halves_across_its_long_axis(off_centre, monkeypatch, table):
    # Nothing to gain from two motions: the cut collapses to one side, and the split offered (a
    # count asked for must be reached) is the start's, halves by area across the bar's axis (x).
    anim, g, D, labels = off_centre
    gain, faces, side, drop = _split_and_drop(anim, g, D, labels, 1, table, monkeypatch)
    x, area = anim.frames[0][anim.faces[faces]].mean(axis=1)[:, 0], g.face_area[faces]
    lo, hi = (0, 1) if x[side == 0].mean() < x[side == 1].mean() else (1, 0)
    assert x[side == lo].max() <= x[side == hi].min() + 1e-9
    assert abs(area[side == 0].sum() - area[side == 1].sum()) <= 0.01 * area.sum()  # (islands of the cut merged)
    np.testing.assert_allclose(gain, drop, rtol=1e-9, atol=1e-9)
    cut = RigidEnergy(anim.frames, anim.faces, g, D).pair_weight
    p = g.pairs
    inside = (labels[p[:, 0]] == 1) & (labels[p[:, 1]] == 1)
    loc = np.full(g.n_faces, -1)
    loc[faces] = np.arange(len(faces))
    crossing = inside & (side[loc[p[:, 0]]] != side[loc[p[:, 1]]])
    np.testing.assert_allclose(gain, -cut[crossing].sum(), rtol=1e-6)  # the data term stays ~0: the gain is the cut


def test_a_part_of_two_faces_splits_into_one_face_each(off_centre):
    anim, g, D, labels = off_centre
    X, F = anim.frames, anim.faces
    en = SearchEnergy(X, F, g, D)
    i, j = g.pairs[np.flatnonzero(labels[g.pairs[:, 0]] == 0)[0]]
    L = np.zeros(len(F), dtype=np.int64)
    L[[i, j]] = 1
    assert moves.split_part(en, L, 1, float(moves.part_data(en, L, 2)[1])) is not None
    gain, faces, side = moves.split_part(en, L, 1, float(moves.part_data(en, L, 2)[1]))
    np.testing.assert_array_equal(faces, sorted((i, j)))
    assert sorted(side) == [0, 1]
    L[i] = 0
    assert moves.split_part(en, L, 1, float(moves.part_data(en, L, 2)[1])) is None  # one face: nothing to split



@pytest.mark.parametrize("table", [True, False])
@pytest.mark.parametrize("search", [True, False])
def test_merge_costs_are_the_energy_change_of_each_merge_refitted_from_scratch(quadruped, monkeypatch, table, search):
    X, F = quadruped.frames, quadruped.faces
    g = nearrigid.dual_graph(X[0], F)
    D = np.random.default_rng(3).gamma(1.0, 1.0, g.n_edges)
    plain = RigidEnergy(X, F, g, D)  # built first: the reference keeps the moment table
    if not table:
        monkeypatch.setattr(energy_module, "_MOMENT_VALUES", 0)
    en = (SearchEnergy if search else RigidEnergy)(X, F, g, D)
    assert (en.face_moments is not None) == table
    L = quadruped.face_parts
    K = int(L.max()) + 1
    pairs, cost = moves.merge_costs(en, L, K)
    li, lj = L[g.pairs[:, 0]], L[g.pairs[:, 1]]
    cut = li != lj
    expected = np.unique(np.stack([np.minimum(li, lj)[cut], np.maximum(li, lj)[cut]], axis=1), axis=0)
    np.testing.assert_array_equal(pairs, expected)  # every adjacent pair once, in order
    E = plain.energy(L)
    drop = []
    for a, b in pairs:
        merged = np.where(L == b, a, L)
        drop.append(plain.energy(merged, K) - E)
    np.testing.assert_allclose(cost, drop, rtol=1e-8, atol=1e-9 * abs(E))


def test_with_fewer_parts_than_candidates_the_best_split_is_the_best_of_all(off_centre):
    anim, g, D, labels = off_centre
    en = SearchEnergy(anim.frames, anim.faces, g, D)
    data = moves.part_data(en, labels, 2)
    splits = [moves.split_part(en, labels, k, float(data[k])) for k in (0, 1)]
    best = max(splits, key=lambda s: s[0])
    got = moves.best_split(en, labels, 2, {})
    assert got is not None and got[0] == best[0] and best is splits[0]  # the two-motion part, not the rigid one
    np.testing.assert_array_equal(got[2], best[2])


def test_search_energy_keeps_the_boundary_weights_asked_for(quadruped):
    X, F, L = quadruped.frames, quadruped.faces, quadruped.face_parts
    g = nearrigid.dual_graph(X[0], F)
    D = np.random.default_rng(4).gamma(1.0, 1.0, g.n_edges)
    fast, plain = SearchEnergy(X, F, g, D, lam=2.5, deformation_weight=0.3), RigidEnergy(X, F, g, D, lam=2.5, deformation_weight=0.3)
    np.testing.assert_allclose(fast.pair_weight, plain.pair_weight, rtol=1e-12)
    np.testing.assert_allclose(fast.energy(L), plain.energy(L), rtol=1e-9)
    assert abs(plain.energy(L) - RigidEnergy(X, F, g, D).energy(L)) > 1e-3 * plain.energy(L)  # not the defaults'


def test_moments_are_updated_when_the_last_part_keeps_its_faces(quadruped, energies):
    # Only parts 0 and 1 exchange faces: the update's rows stop below the last part.
    g, _, plain = energies
    X, F, L = quadruped.frames, quadruped.faces, quadruped.face_parts
    K = int(L.max()) + 1
    en = SearchEnergy(X, F, g, np.zeros(g.n_edges))
    en.moments(L, K)
    base = en._base[0]
    p = g.pairs[(L[g.pairs[:, 0]] == 0) & (L[g.pairs[:, 1]] == 1)]
    assert len(p) > 0
    new = L.copy()
    new[p[:, 1]] = 0
    M = en.moments(new, K)
    assert en._base[0] is base  # an update of the first sum
    np.testing.assert_allclose(M, plain.part_moments(np.arange(len(F)), new, K), rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("case", ["direct fits", "unused vertex"])
def test_search_error_is_the_reports_rigidity_error_on_every_path(quadruped, monkeypatch, case):
    # Without the moment table (a large mesh), and with a vertex no face uses at the end of the
    # vertex list.
    X, F = quadruped.frames, quadruped.faces
    X = np.concatenate([X[:1], X[1:] * 1.25])
    if case == "direct fits":
        monkeypatch.setattr(energy_module, "_MOMENT_VALUES", 0)
    if case == "unused vertex":
        X = np.concatenate([X, X[:, :1] + 5.0], axis=1)
    g = nearrigid.dual_graph(X[0], F)
    en = SearchEnergy(X, F, g, np.zeros(g.n_edges))
    assert (en.face_moments is None) == (case == "direct fits")
    labels = 2 * quadruped.face_parts
    want = nearrigid.rigidity_error(X, F, labels).overall
    assert want > 1.0
    np.testing.assert_allclose(moves.search_error(en, labels), want, rtol=1e-9)


def test_search_energy_answers_like_the_plain_one_without_residuals_and_for_no_parts(quadruped, energies):
    g, fast, plain = energies
    L = quadruped.face_parts
    K = int(L.max()) + 1
    got, want = fast.fit(L, K), plain.fit(L, K)
    assert len(got) == len(want) == 2  # (R, t), as RigidEnergy.fit gives without residuals
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10)
    empty = np.zeros((0, 5 + 13 * fast.T))
    for a, b in zip(fast.fit_moments(empty), plain.fit_moments(empty)):
        assert a.shape == b.shape and a.shape[0] == 0
    pairs, cost = moves.merge_costs(fast, np.zeros(len(L), dtype=np.int64), 1)  # one part: nothing to merge
    assert pairs.shape == (0, 2) and cost.shape == (0,)


def test_swap_energy_weighs_faces_as_asked_and_keeps_the_rest(quadruped):
    # The fixed-K swaps' energy: each face's data weighed by its share of the vertices (or the
    # weights given), rescaled to the mesh's area; the boundary weights stay those asked for.
    X, F = quadruped.frames, quadruped.faces
    g = nearrigid.dual_graph(X[0], F)
    D = np.random.default_rng(10).gamma(1.0, 1.0, g.n_edges)
    opts = RefineParams(lam=2.0, deformation_weight=0.3, max_iterations=3)
    en = SearchEnergy(X, F, g, D, lam=2.0, deformation_weight=0.3)
    deg = np.bincount(F.ravel(), minlength=X.shape[1])
    shares = (1.0 / deg[F]).sum(axis=1)  # every vertex split evenly among its faces
    np.testing.assert_allclose(shares.sum(), X.shape[1], rtol=1e-12)
    rng = np.random.default_rng(11)
    given = rng.uniform(0.0, 1e-3, len(F))
    given[:5] = 0.0  # zero weights are allowed; the total may be below 1
    for weight, want in ((None, shares), (given, given)):
        ew = sm._swap_energy(en, D, weight, opts)
        np.testing.assert_allclose(ew.area, want * g.face_area.sum() / want.sum(), rtol=1e-12)
        np.testing.assert_allclose(ew.pair_weight, en.pair_weight, rtol=1e-12)
        assert ew.lam == 2.0
        # en's vertex moments, not a second sum of them; the face table as if built alone.
        assert ew.tables.vertex is en.tables.vertex
        alone = SearchEnergy(X, F, ew.graph, D, lam=2.0, deformation_weight=0.3)
        np.testing.assert_array_equal(ew.tables.face, alone.tables.face)
    for bad in (-given, np.full(len(F), np.nan), given[:-1]):
        with pytest.raises(nearrigid.InputError, match="swap_weight"):
            sm._swap_energy(en, D, bad, opts)


def _tee():
    """A T of one flat part: a bar 20 x 1 of large triangles (area 0.5) and, from its middle, a
    stem 0.1 x 3 of 1500 tiny ones (area 2e-4): 95 % of the faces hold 1.5 % of the area."""
    xs = np.concatenate([np.arange(0.0, 10.0), [9.95], 9.95 + 0.02 * np.arange(1, 6), np.arange(11.0, 21.0)])
    ys = np.concatenate([[0.0], 1.0 + 0.02 * np.arange(151)])
    nx, ny = len(xs) - 1, len(ys) - 1
    x, y = np.meshgrid(xs, ys, indexing="ij")
    V = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    ci, cj = (c.ravel() for c in np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"))
    keep = (cj == 0) | ((xs[ci] > 9.9) & (xs[ci + 1] < 10.1))
    v = ci[keep] * (ny + 1) + cj[keep]
    F = np.stack([np.stack([v, v + ny + 1, v + ny + 2], 1), np.stack([v, v + ny + 2, v + 1], 1)], 1).reshape(-1, 3)
    used, F = np.unique(F, return_inverse=True)
    return V[used], F.reshape(-1, 3)


def test_split_start_is_across_the_area_weighted_long_axis_whatever_the_face_sizes():
    """The T moves rigidly: nothing to gain from two motions, so the split offered is the start's,
    halves by area across the axis of the part's area-weighted spread, the bar's (x). Weighing
    faces by count (or by the inverse of their area) would make it the stem's axis (y)."""
    V, F = _tee()
    a = np.deg2rad([0.0, 10.0, 25.0, 40.0])
    X = np.stack([V @ np.array([[np.cos(t), np.sin(t), 0], [-np.sin(t), np.cos(t), 0], [0, 0, 1]]) + [t, 2 * t, 0] for t in a])
    g = nearrigid.dual_graph(X[0], F)
    en = RigidEnergy(X, F, g, np.zeros(g.n_edges))
    L = np.zeros(len(F), dtype=np.int64)
    assert np.count_nonzero(g.face_area < 1e-3) > 0.9 * len(F)
    s = moves.split_part(en, L, 0, float(moves.part_data(en, L, 1)[0]))
    assert s is not None
    _, faces, side = s
    np.testing.assert_array_equal(faces, np.arange(len(F)))
    x, area = V[F].mean(axis=1)[:, 0], g.face_area
    lo, hi = (0, 1) if x[side == 0].mean() < x[side == 1].mean() else (1, 0)
    assert x[side == lo].max() < 10.0 < x[side == hi].min()
    np.testing.assert_allclose(area[side == 0].sum(), 0.5 * area.sum(), rtol=1e-9)


def test_when_no_part_of_the_first_candidates_can_split_the_best_of_the_next_ones_is_taken():
    """Eight parts, each a mesh component: four single triangles stretched to half again their
    width (the largest data terms, none can be split), then a 10 x 1 strip stretched uniformly
    (data 0.76, its best split gains 0.50), strips bent at their middle by 6.5, 3 and 2 degrees
    a frame (data 0.70, 0.14, 0.06; the first split gains 0.62). The split is the best of all:
    the bent strip's, not that of the first part after the unsplittable ones."""

    T = 4
    tri = np.array([[0.0, 0, 0], [4.0, 0, 0], [0.0, 4.0, 0]])
    VS, FS = grid_paired(10, 1)
    pieces = [(np.stack([tri * [1 + 0.5 * t, 1, 1] for t in range(T)]) + [0.0, 10.0 * k, 0], np.array([[0, 1, 2]])) for k in range(4)]
    pieces.append((np.stack([VS * [1 + 0.035 * t, 1, 1] for t in range(T)]) + [20.0, 0, 0], FS))
    for k, deg in enumerate([6.5, 3.0, 2.0]):
        pieces.append((turning(VS, 5.0, deg * np.arange(T)) + [20.0, 10.0 * (k + 1), 0], FS))
    start = np.cumsum([0] + [p[0].shape[1] for p in pieces])
    X = np.concatenate([p[0] for p in pieces], axis=1)
    F = np.vstack([p[1] + s for p, s in zip(pieces, start)])
    L = np.repeat(np.arange(8), [len(p[1]) for p in pieces])
    g = nearrigid.dual_graph(X[0], F)
    en = RigidEnergy(X, F, g, np.zeros(g.n_edges))
    data = moves.part_data(en, L, 8)
    order = np.argsort(-data)
    assert set(order[:SPLIT_CANDIDATES].tolist()) == {0, 1, 2, 3}
    splits = [moves.split_part(en, L, k, float(data[k])) for k in range(8)]
    assert all(s is None for s in splits[:4]) and all(s is not None for s in splits[4:])
    assert order[SPLIT_CANDIDATES] == 4 and splits[5][0] > splits[4][0]  # not the first one tried
    got = moves.best_split(en, L, 8, {})
    assert got is not None
    np.testing.assert_array_equal(got[1], np.flatnonzero(L == 5))
    assert got[0] == splits[5][0]
    np.testing.assert_array_equal(got[2], splits[5][2])


@pytest.fixture(scope="module")
def chain5():
    """A chain of five bones, its faces numbered along the chain (0 at one end) and its dual graph."""
    anim = nearrigid.articulated_animation("chain", n_bones=5, target_faces=2000, n_frames=8, seed=1)
    X, F, truth = anim.frames, anim.faces, anim.face_parts
    x = X[0][F].mean(axis=1)[:, 0]
    order = np.argsort([x[truth == k].mean() for k in range(5)])
    bone = np.empty_like(truth)
    for i, k in enumerate(order):
        bone[truth == k] = i
    assert np.all(np.diff([x[bone == k].mean() for k in range(5)]) > 0)  # the chain runs along x
    return X, F, bone, x, nearrigid.dual_graph(X[0], F)


def test_a_step_settles_the_changed_parts_and_their_neighbours(chain5):
    """The faces of bone 3 nearest bone 2 labelled 2: a settle after a step that changed part 1
    refines parts 1 and its neighbours 0 and 2, so the cut 2 | 3 goes back to the joint; parts 3
    and 4, neither changed nor next to a changed part, keep every face."""
    X, F, bone, x, g = chain5
    wrong = (bone == 3) & (x < np.quantile(x[bone == 3], 0.3))
    lab = as_labels(np.where(wrong, 2, bone), len(F))  # numbered as refine numbers them
    part = [int(lab[np.flatnonzero((bone == k) & ~wrong)[0]]) for k in range(5)]
    D = np.zeros(g.n_edges)
    s = sm._Search(X=X, F=F, graph=g, D=D, en=SearchEnergy(X, F, g, D), params=RefineParams(), n_comp=1)
    out = s.settle(lab, changed=[part[1]])
    assert np.mean(out[wrong] == part[3]) > 0.9
    far = (bone >= 3) & ~wrong
    np.testing.assert_array_equal(out[far], lab[far])
    out = s.settle(lab, changed=[part[0]])  # part 2 is not next to part 0: the misplaced cut stays
    np.testing.assert_array_equal(out[wrong], lab[wrong])


def test_a_step_settles_the_neighbours_on_either_side_whatever_the_face_numbering(chain5):
    """The faces numbered along the chain, so that a cut's dual edges all list the lower part
    first: a settle of part 1 still refines its neighbour 2 (listed second) and one of part 3 its
    neighbour 2 (listed first); either way the misplaced cut 2 | 3 goes back to the joint."""
    X, F, bone, x, _ = chain5
    order = np.argsort(x, kind="stable")
    F, bone, x = F[order], bone[order], x[order]
    g = nearrigid.dual_graph(X[0], F)
    wrong = (bone == 3) & (x < np.quantile(x[bone == 3], 0.3))
    lab = as_labels(np.where(wrong, 2, bone), len(F))
    part = [int(lab[np.flatnonzero((bone == k) & ~wrong)[0]]) for k in range(5)]
    D = np.zeros(g.n_edges)
    s = sm._Search(X=X, F=F, graph=g, D=D, en=SearchEnergy(X, F, g, D), params=RefineParams(), n_comp=1)
    for changed in (part[1], part[3]):
        out = s.settle(lab, changed=[changed])
        assert np.mean(out[wrong] == part[3]) > 0.9


def _recording(monkeypatch, *names):
    """Replace ``split_merge.<name>`` for each name by a wrapper that records each call's arguments and result (in one list, in call order)."""
    calls = []
    for name in names:
        real = getattr(sm, name)

        def spy(*args, _real=real, **kwargs):
            out = _real(*args, **kwargs)
            calls.append((args, kwargs, out))
            return out

        monkeypatch.setattr(sm, name, spy)
    return calls


@pytest.mark.parametrize("mode", ["parts", "max_error", "part_cost"])
def test_every_history_entry_is_the_count_and_error_of_a_labelling_the_search_held(chain5, monkeypatch, mode):
    """History entries are (K, error) of labellings the search scored; from ten parts (each bone
    cut in two) the search merges, in ``max_error`` mode while within the bound (1 per mille)."""
    X, F, bone, x, g = chain5
    halves = 2 * bone + (x > np.array([np.median(x[bone == k]) for k in range(5)])[bone])
    start = {"parts": bone, "max_error": halves, "part_cost": halves}[mode]
    options = {"parts": {"parts": 7}, "max_error": {"max_error": 1.0}, "part_cost": {"part_cost": 0.05}}[mode]
    scored = _recording(monkeypatch, "search_error")
    res = sm.split_merge(X, F, start, graph=g, **options)
    seen = {(int(args[1].max()) + 1, out) for args, _, out in scored}
    assert res.history and all((k, e) in seen for k, e in res.history)
    assert res.history[-1][0] == res.n_parts
    counts = [k for k, _ in res.history]
    assert any(b < a for a, b in zip(counts, counts[1:]))  # merges were made
    if mode == "max_error":
        assert all(e <= 1.0 for _, e in res.history) and res.n_parts < 10


def test_with_max_parts_the_search_splits_no_further(chain5):
    """A bound no count meets: splits stop at ``max_parts``, and no merge keeps the error within it."""
    X, F, bone, x, g = chain5
    res = sm.split_merge(X, F, np.zeros(len(F), dtype=np.int64), graph=g, max_error=1e-9, max_parts=4)
    assert [k for k, _ in res.history][:4] == [1, 2, 3, 4]
    assert max(k for k, _ in res.history) == 4 and res.n_parts == 4


def test_the_start_and_the_result_get_full_refinements_the_steps_short_ones_the_swaps_one_on_their_energy(chain5, monkeypatch):
    X, F, bone, x, g = chain5
    weight = np.where(bone == 2, 5.0, 1.0)
    calls = _recording(monkeypatch, "refine", "refined_labels")
    res = sm.split_merge(X, F, bone, graph=g, parts=6, swap_weight=weight, max_iterations=3)
    assert res.n_parts == 6
    iterations = [kw.get("max_iterations") for _, kw, _ in calls]
    active = [kw.get("active") is not None for _, kw, _ in calls]
    area = [kw["energy"].graph.face_area for _, kw, _ in calls]
    assert iterations[0] == 3 and not active[0]  # the start
    assert iterations[-1] is None and not active[-1]  # the result, with the refine_params given (3)
    assert calls[-1][1]["refine_params"].max_iterations == 3
    steps = [i for i, n in enumerate(iterations) if n == SPLIT_MERGE_STEP_ITERATIONS]
    swaps = [i for i, n in enumerate(iterations) if n == 1]
    assert steps and swaps and len(steps) + len(swaps) + 2 == len(calls)
    assert all(active[i] for i in steps + swaps)
    for i in steps:
        np.testing.assert_allclose(area[i], g.face_area, rtol=1e-12)
    for i in swaps:  # the swaps' energy: each face weighed as asked
        np.testing.assert_allclose(area[i], weight * (g.face_area.sum() / weight.sum()), rtol=1e-12)


def test_every_refinement_of_the_search_runs_with_the_parameters_given(chain5, monkeypatch):
    X, F, bone, x, g = chain5
    calls = _recording(monkeypatch, "refine", "refined_labels")
    sm.split_merge(X, F, bone, graph=g, parts=6, reach=0.2, max_sweeps=1, max_iterations=3)
    asked = RefineParams(reach=0.2, max_sweeps=1, max_iterations=3)
    assert len(calls) > 2 and all(kw.get("refine_params") == asked for _, kw, _ in calls)


def test_the_swaps_are_scored_by_the_rigidity_error_of_this_mesh_by_default(chain5, monkeypatch):
    X, F, bone, x, g = chain5
    swaps = _recording(monkeypatch, "part_swap")
    sm.split_merge(X, F, bone, graph=g, parts=5)
    score = swaps[0][1]["score"]
    for labels in (bone // 2, (x > np.median(x)).astype(np.int64)):  # parts over joints: errors to get right
        want = nearrigid.rigidity_error(X, F, labels).overall
        assert want > 1.0
        np.testing.assert_allclose(score(labels), want, rtol=1e-9)


def test_parts_that_cannot_split_are_merged_down_to_the_count_asked():
    """Two separate squares of two triangles, every triangle its own part: no part splits, so the
    search merges the four down to the two asked, one per square."""
    quad = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 1.0, 0], [0.0, 1.0, 0]])
    V = np.concatenate([quad, quad + [3.0, 0, 0]])
    X = np.stack([V, np.concatenate([quad * [1.2, 1.0, 1.0], quad + [3.0, 0.5, 0]]), np.concatenate([quad, quad * 0.8 + [3.0, 0, 0]])])
    F = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    res = sm.split_merge(X, F, np.arange(4), parts=2)
    assert res.n_parts == 2
    assert res.labels[0] == res.labels[1] != res.labels[2] == res.labels[3]


def test_a_count_no_split_can_reach_names_the_count_reached():
    """One part over three separate triangles: every way to cut it leaves a side in pieces, so no
    split is offered and the search stops at one part, which the error names."""
    tri = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 1.0, 0]])
    V = np.concatenate([tri + [3.0 * k, 0, 0] for k in range(3)])
    X = np.stack([V, V * [1.2, 1.0, 1.0], V * [1.0, 0.8, 1.0]])
    F = np.arange(9).reshape(3, 3)
    with pytest.raises(sm.UnreachablePartCount, match="^3 connected parts cannot be made: none of 1 parts splits into two "
                       "connected patches; nearest reachable: 1$") as info:
        sm.split_merge(X, F, np.zeros(3, dtype=np.int64), parts=3)
    assert info.value.nearest == 1


def test_a_merge_move_joins_the_cheapest_pair_and_keeps_the_parts_numbered_0_to_k_minus_2(chain5):
    """Bone 1 cut in two (parts 1 and 2) among six parts: its halves turn alike, the cheapest
    merge; the last part (5) takes the freed number 2."""
    X, F, bone, x, g = chain5
    en = SearchEnergy(X, F, g, np.zeros(g.n_edges))
    move = moves.merge_move(en, _six_parts(chain5), 6)
    assert move.changed == [1]
    np.testing.assert_array_equal(move.labels, np.select([bone == 4, bone >= 2], [2, bone + 1], bone))


def _six_parts(chain5):
    """The five bones, bone 1 cut in two (parts 1 and 2)."""
    X, F, bone, x, g = chain5
    labels = np.where(bone >= 2, bone + 1, bone)
    labels[(bone == 1) & (x > np.median(x[bone == 1]))] = 2
    return labels


def test_an_error_equal_to_the_bound_is_within_it(chain5):
    """``max_error`` holds with equality: a start exactly at the bound is not split, and a merge
    whose error is exactly the bound is made. From six parts (bone 1 in two) the search merges
    the halves (error e5 > e6, the start's) and stops before joining two bones."""
    X, F, bone, x, g = chain5
    six = _six_parts(chain5)
    (k6, e6), (k5, e5) = sm.split_merge(X, F, six, graph=g, max_error=1.0).history
    assert (k6, k5) == (6, 5) and e5 > e6
    assert sm.split_merge(X, F, six, graph=g, max_error=e5).history == [(6, e6), (5, e5)]
    assert sm.split_merge(X, F, six, graph=g, max_error=e6).history == [(6, e6)]


def test_a_merge_is_tried_with_a_short_refinement_of_the_merged_part_and_its_neighbours(chain5, monkeypatch):
    X, F, bone, x, g = chain5
    calls = _recording(monkeypatch, "refine", "refined_labels")
    res = sm.split_merge(X, F, _six_parts(chain5), graph=g, max_error=1.0)
    assert [k for k, _ in res.history] == [6, 5]
    trials = calls[1:-1]  # between the start's and the result's refinements
    assert len(trials) == 2  # the halves' merge, then the one that breaks the bound
    for args, kw, _ in trials:
        assert kw["max_iterations"] == SPLIT_MERGE_STEP_ITERATIONS
        merged, active = args[2], kw["active"]
        li, lj = merged[g.pairs[:, 0]], merged[g.pairs[:, 1]]
        bands = [np.isin(merged, np.union1d([a], np.concatenate([lj[li == a], li[lj == a]]))) for a in range(5)]
        assert active is not None and any(np.array_equal(active, band) for band in bands)
        assert 0 < active.sum() < len(F)


def test_a_labelling_asked_again_is_not_refitted(quadruped, energies, monkeypatch):
    """:meth:`SearchEnergy.fit` remembers: the same labelling again gives the same (read-only)
    arrays without a new fit."""
    g = energies[0]
    en = SearchEnergy(quadruped.frames, quadruped.faces, g, np.zeros(g.n_edges))
    L = quadruped.face_parts
    K = int(L.max()) + 1
    first = en.fit(L, K, residuals=True)
    calls = []
    real = RigidEnergy.fit_moments
    monkeypatch.setattr(RigidEnergy, "fit_moments", lambda self, M: calls.append(len(M)) or real(self, M))
    again = en.fit(L, K, residuals=True)
    assert calls == [] and all(a is b for a, b in zip(first, again))
    assert not any(a.flags.writeable for a in again)


def test_the_part_fits_remembered_are_the_last_max_parts_rows(quadruped, energies, monkeypatch):
    """With the smallest memory (64 part fits): 64 rows asked again are all remembered; one more
    row pushes out the oldest, which alone is fitted again."""
    from nearrigid.refinement import search_energy as search_module

    monkeypatch.setattr(search_module, "_REMEMBERED_PART_BYTES", 0)
    g = energies[0]
    en = SearchEnergy(quadruped.frames, quadruped.faces, g, np.zeros(g.n_edges))
    assert en._max_parts == 64
    M = en.part_moments(np.arange(65), np.arange(65), 65)  # one face a part: 65 different rows
    calls = []
    real = RigidEnergy.fit_moments
    monkeypatch.setattr(RigidEnergy, "fit_moments", lambda self, rows: calls.append(len(rows)) or real(self, rows))
    en.fit_moments(M[:64])
    en.fit_moments(M[:64])
    assert calls == [64]
    en.fit_moments(M[64:])
    R, t, sq = en.fit_moments(M[:64])
    assert calls == [64, 1, 1]
    R0, t0, sq0 = real(en, M[:64])
    np.testing.assert_allclose(R, R0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sq, sq0, rtol=1e-12, atol=1e-15)


def _counted_fits(monkeypatch, cls) -> list:
    """The row count of every later call of ``cls.fit_moments``."""
    calls = []
    real = cls.fit_moments
    monkeypatch.setattr(cls, "fit_moments", lambda self, rows: calls.append(len(rows)) or real(self, rows))
    return calls


def test_the_part_fits_remembered_fill_the_byte_budget(quadruped, energies, monkeypatch):
    """A budget of 1000 remembered fits (a fit: its moment row as key, R, t and sq, in float64)
    and a byte short of 1001: 1000 rows asked again are all remembered, one more row pushes out
    the oldest alone."""
    from nearrigid.refinement import search_energy as search_module

    g = energies[0]
    probe = SearchEnergy(quadruped.frames, quadruped.faces, g, np.zeros(g.n_edges))
    M = probe.part_moments(np.arange(1001), np.arange(1001), 1001)  # one face a part: 1001 different rows
    R, t, _ = probe.fit_moments(M[:1])
    one = M[0].nbytes + R[0].nbytes + t[0].nbytes + 8
    monkeypatch.setattr(search_module, "_REMEMBERED_PART_BYTES", 1001 * one - 1)
    en = SearchEnergy(quadruped.frames, quadruped.faces, g, np.zeros(g.n_edges))
    calls = _counted_fits(monkeypatch, RigidEnergy)
    en.fit_moments(M[:1000])
    en.fit_moments(M[:1000])
    assert calls == [1000]
    en.fit_moments(M[1000:])
    en.fit_moments(M[:1000])
    assert calls == [1000, 1, 1]


def test_the_last_eight_labellings_are_remembered(quadruped, energies, monkeypatch):
    """Eight labellings asked again are not refitted; a ninth pushes out the oldest, which alone is fitted again."""
    g = energies[0]
    en = SearchEnergy(quadruped.frames, quadruped.faces, g, np.zeros(g.n_edges))
    K = int(quadruped.face_parts.max()) + 1
    walk = []
    for i in range(9):  # nine labellings, each with its own faces moved to part 0
        L = quadruped.face_parts.copy()
        L[[7 * i + 1, 7 * i + 2]] = 0
        walk.append(L)
    calls = _counted_fits(monkeypatch, SearchEnergy)
    for L in walk[:8]:
        en.fit(L, K)
    n = len(calls)
    for L in walk[:8]:
        en.fit(L, K)
    assert len(calls) == n
    en.fit(walk[8], K)
    for L in walk[1:9]:
        en.fit(L, K)
    assert len(calls) == n + 1
    en.fit(walk[0], K)
    assert len(calls) == n + 2


def test_the_default_search_takes_at_most_two_steps_per_starting_part(chain5):
    """From one part with every split worth making (part cost 0): two splits, then it stops."""
    X, F, bone, x, g = chain5
    res = sm.split_merge(X, F, np.zeros(len(F), dtype=np.int64), graph=g, part_cost=0.0)
    assert [k for k, _ in res.history][:3] == [1, 2, 3] and res.n_parts == 3


def test_the_default_search_merges_while_a_merge_costs_less_than_the_part_cost(chain5):
    """From ten parts (each bone cut in two): the five needless cuts go, one merge at a time."""
    X, F, bone, x, g = chain5
    halves = 2 * bone + (x > np.array([np.median(x[bone == k]) for k in range(5)])[bone])
    res = sm.split_merge(X, F, halves, graph=g, part_cost=0.05)
    assert [k for k, _ in res.history][:6] == [10, 9, 8, 7, 6, 5] and res.n_parts == 5


def test_a_step_whose_gain_equals_the_part_cost_is_not_made(chain5, monkeypatch):
    """The part cost is a strict bar: the first split (from one part) and the first merge (of two
    bones) made at a lower cost are not made when the part cost equals their gain or cost."""
    X, F, bone, x, g = chain5
    one = np.zeros(len(F), dtype=np.int64)
    splits = _recording(monkeypatch, "split_move")
    assert sm.split_merge(X, F, one, graph=g, part_cost=0.0).history[1][0] == 2
    gain = splits[0][2].gain
    assert gain > 0 and sm.split_merge(X, F, one, graph=g, part_cost=gain).history[1:] == []
    merges = _recording(monkeypatch, "merge_move")
    assert sm.split_merge(X, F, bone, graph=g, part_cost=1e6).history[1][0] == 4
    cost = -merges[0][2].gain
    assert cost > 0 and all(k >= 5 for k, _ in sm.split_merge(X, F, bone, graph=g, part_cost=cost).history)


def test_an_exact_count_over_splits_by_a_fifth_then_merges_down(chain5):
    X, F, bone, x, g = chain5
    res = sm.split_merge(X, F, bone, graph=g, parts=7)
    assert max(k for k, _ in res.history) == 7 + 2 and res.n_parts == 7  # ceil(0.2 * 7) = 2


def test_an_exact_count_is_kept_when_the_over_split_finds_nothing_to_split():
    """Two separate triangles, one part each, two parts asked for: the over-split (to three)
    finds no part to split, and the two parts are the answer."""
    tri = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 1.0, 0]])
    V = np.concatenate([tri, tri + [3.0, 0, 0]])
    X = np.stack([V, V * [1.2, 1.0, 1.0], V * [1.0, 0.8, 1.0]])
    F = np.arange(6).reshape(2, 3)
    res = sm.split_merge(X, F, np.array([0, 1]), parts=2)
    np.testing.assert_array_equal(res.labels, [0, 1])
