"""Shortest paths on the dual graph: the incremental multi-source distance."""

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from nearrigid.paper.paths import add_sources, multi_source_distance


def _random_graph(rng, n):
    """Symmetric positive weights over several magnitudes (so path sums round), a few components."""
    e = int(rng.integers(n, 3 * n))
    i, j = rng.integers(0, n, e), rng.integers(0, n, e)
    keep = i != j
    i, j = i[keep], j[keep]
    w = rng.random(len(i)) * 10.0 ** rng.integers(-3, 3, len(i)) + 1e-6
    W = sp.csr_matrix((np.concatenate([w, w]), (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(n, n))
    W.sum_duplicates()
    return W


def test_adding_sources_one_set_at_a_time_gives_the_distance_from_all_of_them_bit_for_bit():
    rng = np.random.default_rng(4)
    changed = 0
    for _ in range(200):
        n = int(rng.integers(2, 120))
        W = _random_graph(rng, n)
        sources = list(rng.choice(n, int(rng.integers(0, 3)), replace=False))
        dist = multi_source_distance(W, sources)
        for _ in range(int(rng.integers(1, 6))):
            # Far faces, as the feature search adds, and random ones.
            far = np.flatnonzero(np.isfinite(dist))
            pick = far[np.argsort(dist[far])[-3:]] if far.size and rng.random() < 0.5 else rng.choice(n, 3)
            before = dist.copy()
            new = add_sources(W, dist, pick)
            np.testing.assert_array_equal(dist, before)  # the input is left alone
            dist = new
            sources = sorted(set(sources) | set(int(f) for f in pick))
            want = multi_source_distance(W, sources)
            np.testing.assert_array_equal(dist, want)  # bit for bit, inf where unreachable
            changed += int(np.any(dist != before))
    assert changed > 100


def test_added_sources_leave_the_input_alone_and_reach_components_no_old_source_reached():
    # Two components: 0-1-2 and 3-4; the old sources are in the first only.
    W = sp.csr_matrix((np.array([1.0, 1.0, 2.0, 2.0, 0.5, 0.5]), ([0, 1, 1, 2, 3, 4], [1, 0, 2, 1, 4, 3])), shape=(5, 5))
    dist = multi_source_distance(W, [0])
    np.testing.assert_array_equal(dist, [0.0, 1.0, 3.0, np.inf, np.inf])
    kept = dist.copy()
    np.testing.assert_array_equal(add_sources(W, dist, [4]), [0.0, 1.0, 3.0, 0.5, 0.0])
    np.testing.assert_array_equal(add_sources(W, dist, [2]), [0.0, 1.0, 0.0, np.inf, np.inf])
    got = add_sources(W, dist, [])
    np.testing.assert_array_equal(got, kept)
    assert got is not dist
    np.testing.assert_array_equal(dist, kept)
    # From no old source at all: every distance inf, so the search is not limited.
    np.testing.assert_array_equal(add_sources(W, np.full(5, np.inf), [3]), [np.inf, np.inf, np.inf, 0.0, 0.5])


def test_landmarks_from_given_start_rows_are_those_searched_afresh():
    from nearrigid.paper.paths import distance_rows, farthest_point_landmarks

    rng = np.random.default_rng(8)
    for _ in range(60):
        n = int(rng.integers(3, 80))
        W = _random_graph(rng, n)
        _, comp = connected_components(W, directed=False)
        # Repeated start faces, and components without one.
        start = rng.choice(n, int(rng.integers(1, 6)))
        for face_component in (None, comp):
            count = int(rng.integers(1, n + 2))
            want = farthest_point_landmarks(W, count, start, face_component)
            got = farthest_point_landmarks(W, count, start, face_component, start_rows=distance_rows(W, start))
            np.testing.assert_array_equal(got[0], want[0])
            assert got[1].dtype == want[1].dtype == np.float32
            np.testing.assert_array_equal(got[1], want[1])
