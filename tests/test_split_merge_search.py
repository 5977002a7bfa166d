"""The split/merge search's shortcuts give what the plain computations give (nearrigid.split_merge)."""

import importlib

import numpy as np
import pytest

import nearrigid
from nearrigid.constants import SPLIT_CANDIDATES
from nearrigid.refine import RigidEnergy

sm = importlib.import_module("nearrigid.split_merge")  # the module: the package re-exports the function under its name


@pytest.fixture(scope="module")
def quadruped():
    # Blended seams: parts that are not exactly rigid, so every fit has residuals to get wrong.
    return nearrigid.articulated_animation(target_faces=1500, n_frames=10, seed=5, blend=0.15)


@pytest.fixture(scope="module")
def energies(quadruped):
    X, F = quadruped.frames, quadruped.faces
    g = nearrigid.dual_graph(X[0], F)
    D = np.random.default_rng(1).gamma(1.0, 1.0, g.n_edges)
    return g, sm._SearchEnergy(X, F, g, D), RigidEnergy(X, F, g, D)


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
    en = sm._SearchEnergy(X, F, g, np.zeros(g.n_edges))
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
    pairs, cost = sm._merge_costs(fast, L, K)
    pairs0, cost0 = sm._merge_costs(plain, L, K)
    np.testing.assert_array_equal(pairs, pairs0)
    np.testing.assert_allclose(cost, cost0, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("group", [1, 2])
@pytest.mark.parametrize("floor", [-np.inf, 0.05, 0.5])
def test_pruned_split_search_finds_the_exhaustive_best(quadruped, energies, group, floor):
    _, en, _ = energies
    # group 1: the true parts (the best split is not the largest part's); group 2: pairs of parts
    # merged, so one split gains more than any other part's data term and the rest are skipped.
    L = nearrigid._validate.compact_labels(quadruped.face_parts // group)
    K = int(L.max()) + 1
    data = sm._part_data(en, L, K)
    order = np.argsort(-data)[:SPLIT_CANDIDATES]
    splits = [s for s in (sm._split(en, L, int(k), float(data[k])) for k in order) if s is not None]
    best = max(splits, key=lambda s: s[0])
    cache = {}
    got = sm._best_split(en, L, K, cache, floor)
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
    en = sm._SearchEnergy(X, F, g, np.zeros(g.n_edges))
    labels = 2 * quadruped.face_parts  # parts 0, 2, 4, ...: compacted the way rigidity_error numbers them
    want = nearrigid.rigidity_error(X, F, labels).overall
    assert want > 1.0  # the stretch leaves a residual to get right
    np.testing.assert_allclose(sm._error(en, labels), want, rtol=1e-9)
