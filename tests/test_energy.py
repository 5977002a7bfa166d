"""The refinement's energy (nearrigid.refinement.energy) and its moment table (nearrigid.refinement.moments)."""

import numpy as np
import pytest

import nearrigid
from nearrigid.geometry import fit_weighted_rigid_motions
from nearrigid.refinement import energy as energy_module
from nearrigid.refinement.energy import MomentTables, RigidEnergy
from nearrigid.refinement.moments import MomentLayout, vertex_moment_rows


def _rotation(angle, axis):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


@pytest.fixture(scope="module")
def walker():
    return nearrigid.articulated_animation(target_faces=1200, n_frames=6, seed=7)


@pytest.mark.parametrize("T", [1, 2, 7])
def test_the_moment_columns_tile_the_row_in_the_documented_order(T):
    cols = MomentLayout(T)
    assert cols.width == 5 + 13 * T
    used = np.zeros(cols.width, dtype=int)
    for part in (cols.weight, cols.p, cols.pp, cols.q, cols.qq, cols.pq):
        used[part] += 1
    np.testing.assert_array_equal(used, 1)  # every column once, none left over
    assert (cols.weight, cols.p, cols.pp) == (0, slice(1, 4), 4)
    assert cols.q.start == 5 and cols.qq.start == cols.q.stop and cols.pq.start == cols.qq.stop and cols.pq.stop == cols.width
    for t in range(T):
        q = np.arange(cols.width)[cols.q].reshape(T, 3)[t]
        np.testing.assert_array_equal(np.arange(cols.width)[cols.q_frame(t)], q)
        assert cols.qq_frame(t) == cols.qq.start + t
        np.testing.assert_array_equal(np.arange(cols.width)[cols.pq_frame(t)], np.arange(cols.width)[cols.pq].reshape(T, 9)[t])


def test_a_vertex_row_holds_its_own_products():
    P = np.array([[1.0, 2.0, 3.0]])
    Q = np.array([[[4.0, 5.0, 6.0], [-1.0, 0.0, 2.0]]])  # (1, T = 2, 3)
    row = np.full((1, MomentLayout(2).width), np.nan)
    vertex_moment_rows(P, Q, row)
    cols = MomentLayout(2)
    assert row[0, cols.weight] == 1.0
    np.testing.assert_array_equal(row[0, cols.p], P[0])
    assert row[0, cols.pp] == 14.0
    np.testing.assert_array_equal(row[0, cols.q], Q[0].ravel())
    np.testing.assert_array_equal(row[0, cols.qq], [77.0, 5.0])
    np.testing.assert_array_equal(row[0, cols.pq], np.concatenate([np.outer(P[0], Q[0, t]).ravel() for t in range(2)]))


def test_the_tables_are_built_once_and_reading_them_sets_nothing_else(walker, monkeypatch):
    X, F = walker.frames, walker.faces
    g = nearrigid.dual_graph(X[0], F)
    en = RigidEnergy(X, F, g, np.zeros(g.n_edges))
    before = set(vars(en))
    tables = en.tables
    assert isinstance(tables, MomentTables)
    assert set(vars(en)) - before == {"tables"}  # the cached value itself, no other attribute
    assert en.tables is tables and en.face_moments is tables.face
    n, m = X.shape[1], len(F)
    np.testing.assert_allclose(tables.vertex, en.vertex_rows(np.arange(n)), rtol=0, atol=0)
    np.testing.assert_allclose(tables.face, en.corners(np.arange(m), n) @ tables.vertex, rtol=1e-15, atol=0)
    monkeypatch.setattr(energy_module, "_MOMENT_VALUES", m * MomentLayout(X.shape[0]).width - 1)
    small = RigidEnergy(X, F, g, np.zeros(g.n_edges))
    assert small.tables is None and small.face_moments is None


def test_a_given_vertex_table_is_used_as_is_and_the_face_table_is_the_one_built_from_scratch(walker):
    # The vertex moments depend on the frames only: an energy with other face areas takes
    # another's vertex table, and its face table is the same bits as summing its own.
    import dataclasses

    X, F = walker.frames, walker.faces
    g = nearrigid.dual_graph(X[0], F)
    first = RigidEnergy(X, F, g, np.zeros(g.n_edges))
    weights = np.random.default_rng(2).random(len(F)) + 0.1
    other = dataclasses.replace(g, face_area=weights)
    shared = RigidEnergy(X, F, other, np.zeros(g.n_edges), vertex_table=first.tables.vertex)
    own = RigidEnergy(X, F, other, np.zeros(g.n_edges))
    assert shared.tables.vertex is first.tables.vertex
    np.testing.assert_array_equal(shared.tables.vertex, own.tables.vertex)
    np.testing.assert_array_equal(shared.tables.face, own.tables.face)
    assert not np.array_equal(shared.tables.face, first.tables.face)  # the areas do count


def test_fits_from_moments_recover_exact_rigid_motions(walker):
    # Every bone of the synthetic walker moves rigidly (blend 0): vertex-weighted fits of each
    # bone's vertices recover a motion that reproduces them, with zero residual.
    X, F = walker.frames, walker.faces
    g = nearrigid.dual_graph(X[0], F)
    en = RigidEnergy(X, F, g, np.zeros(g.n_edges))
    vp = walker.vertex_parts
    K = int(vp.max()) + 1
    S = np.zeros((K, X.shape[1]))
    S[vp, np.arange(X.shape[1])] = 1.0
    R, t, sq = en.fit_moments(S @ en.tables.vertex)
    pred = np.einsum("ktab,vb->ktva", R, X[0])[vp, :, np.arange(X.shape[1])] + t[vp]  # (n, T, 3)
    np.testing.assert_allclose(pred, np.swapaxes(X, 0, 1), rtol=0, atol=1e-9 * np.abs(X).max())
    np.testing.assert_allclose(sq, 0.0, atol=1e-12 * float((X**2).sum()))  # the moments cancel to round-off
    R0, t0 = fit_weighted_rigid_motions(X, vp, np.arange(X.shape[1]), np.ones(X.shape[1]), K)
    np.testing.assert_allclose(R, R0, rtol=0, atol=1e-10)
    np.testing.assert_allclose(t, t0, rtol=0, atol=1e-10)


def test_residual_coefficients_give_every_vertexs_squared_residual(walker):
    X, F = walker.frames, walker.faces
    g = nearrigid.dual_graph(X[0], F)
    en = RigidEnergy(X, F, g, np.zeros(g.n_edges))
    rng = np.random.default_rng(3)
    T = X.shape[0]
    R = np.stack([np.stack([_rotation(a, rng.standard_normal(3)) for a in rng.uniform(0, 3, T)]) for _ in range(2)])
    t = rng.standard_normal((2, T, 3))
    v = np.arange(0, X.shape[1], 7)
    got = en.vertex_rows(v) @ en.residual_coefficients(R, t)
    direct = ((np.einsum("ktab,vb->vkta", R, X[0, v]) + t[None] - np.swapaxes(X[:, v], 0, 1)[:, None]) ** 2).sum(axis=(2, 3))
    np.testing.assert_allclose(got, direct, rtol=1e-10, atol=1e-10 * direct.max())


def test_the_boundary_weight_is_lambda_length_and_the_deformation_factor():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    F = np.array([[0, 1, 2], [1, 3, 2]])
    X = np.stack([V, V])
    g = nearrigid.dual_graph(V, F)
    D = np.array([3.0])
    en = RigidEnergy(X, F, g, D, lam=2.0, deformation_weight=0.25)
    # One dual edge of length sqrt(2) on a unit square; avg(D) = 3 there, so the factor is 1/2.
    np.testing.assert_allclose(en.pair_weight, [2.0 * np.sqrt(2.0) / 1.0 * (0.75 + 0.25 * 0.5)], rtol=1e-15)
    assert en.boundary_total(np.array([0, 1])) == en.pair_weight[0] and en.boundary_total(np.array([1, 1])) == 0.0


def test_frame_means_are_numpys_means_bit_for_bit():
    from nearrigid.geometry import frame_means

    # The refinement centres every frame by these: they must be np.mean's own values, so that the
    # faster sum changes no fit, cost or label.
    rng = np.random.default_rng(7)
    for T, n in ((1, 3), (4, 1001), (3, 70_000)):
        X = rng.normal(size=(T, n, 3)) * 10.0 ** rng.integers(-3, 4, size=(1, n, 1)) + rng.normal(size=(T, 1, 3))
        np.testing.assert_array_equal(frame_means(X), X.mean(axis=1))
    anim = nearrigid.articulated_animation(target_faces=600, n_frames=5, seed=2)
    np.testing.assert_array_equal(frame_means(anim.frames), anim.frames.mean(axis=1))


def test_remembered_part_moments_are_part_moments_bit_for_bit_and_sum_only_new_parts(walker, monkeypatch):
    g = nearrigid.dual_graph(walker.frames[0], walker.faces)
    en = RigidEnergy(walker.frames, walker.faces, g, np.zeros(g.n_edges))
    labels = walker.face_parts.astype(np.int64)
    K = int(labels.max()) + 1
    rng = np.random.default_rng(2)
    summed = []
    real = en.part_moments

    def counted(faces_idx, part, n_parts):
        summed.append(np.unique(part))
        return real(faces_idx, part, n_parts)

    monkeypatch.setattr(en, "part_moments", counted)
    for step in range(4):
        fixed = np.flatnonzero(rng.random(len(labels)) < 0.8) if step else np.arange(len(labels))
        summed.clear()
        got = en.remembered_part_moments(fixed, labels[fixed], K + 1)  # part K has no faces: a zero row
        want = real(fixed, labels[fixed], K + 1)
        assert got.tobytes() == want.tobytes()
        assert not got[K].any() and len(summed) == 1
        summed.clear()
        again = en.remembered_part_moments(fixed, labels[fixed], K + 1)
        assert again.tobytes() == want.tobytes()
        assert summed == []  # every part's faces were remembered: nothing summed
    moved = labels.copy()
    moved[labels == 0] = 1  # part 0 gone into part 1: only part 1 is new
    summed.clear()
    got = en.remembered_part_moments(np.arange(len(labels)), moved, K)
    assert got.tobytes() == real(np.arange(len(labels)), moved, K).tobytes()
    np.testing.assert_array_equal(np.concatenate(summed), [1])
