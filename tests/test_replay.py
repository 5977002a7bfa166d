"""pipeline.replay: fast-simplification's replay of the collapses, the same arrays as the library's."""

from __future__ import annotations

import fast_simplification
import numpy as np
import pytest

from helpers import SHARED_DATA, read_plain_obj
from pipeline.coarse import _simplify
from pipeline.replay import replay_collapses


def _sphere(n_sub: int = 3):
    import trimesh

    m = trimesh.creation.icosphere(n_sub)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def _same(ours, theirs):
    for a, b in zip(ours, theirs):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("target", [40, 200, 1000])
def test_the_library_replay_on_the_horse(target):
    V, F = read_plain_obj(SHARED_DATA / "horse-gallop" / "horse-gallop.obj")
    _, _, collapses = _simplify(V, F, target, 5.0)
    theirs = fast_simplification.replay_simplification(V.copy(), F.copy(), collapses.copy())
    ours = replay_collapses(V, F, collapses)
    _same(ours, theirs)
    assert len(ours[1]) <= 1.1 * target and (ours[2] >= 0).all()


def test_unreferenced_vertices_map_to_minus_one_as_in_the_library():
    V, F = _sphere()
    # two vertices no face uses, one among the others and one at the end
    V = np.vstack([V[:100], [[5.0, 5.0, 5.0]], V[100:], [[6.0, 6.0, 6.0]]])
    F = np.where(F >= 100, F + 1, F)
    _, _, collapses = _simplify(V, F, 100, 5.0)
    theirs = fast_simplification.replay_simplification(V.copy(), F.copy(), collapses.copy())
    ours = replay_collapses(V, F, collapses)
    _same(ours, theirs)
    np.testing.assert_array_equal(np.flatnonzero(ours[2] < 0), [100, len(V) - 1])


def test_inputs_are_not_modified():
    V, F = _sphere()
    _, _, collapses = _simplify(V, F, 100, 5.0)
    copies = V.copy(), F.copy(), collapses.copy()
    replay_collapses(V, F, collapses)
    for a, b in zip((V, F, collapses), copies):
        np.testing.assert_array_equal(a, b)


def test_a_release_without_the_private_steps_gets_the_library_function(monkeypatch):
    # fast-simplification's compiled steps are private; another release may not have them.
    import pipeline.replay as replay

    V, F = _sphere()
    _, _, collapses = _simplify(V, F, 100, 5.0)
    theirs = fast_simplification.replay_simplification(V.copy(), F.copy(), collapses.copy())
    monkeypatch.setattr(replay, "_PRIVATE_STEPS", (*replay._PRIVATE_STEPS, "a_step_of_another_release"))
    calls = []
    real = fast_simplification.replay_simplification
    monkeypatch.setattr(fast_simplification, "replay_simplification", lambda *a: calls.append(1) or real(*a))
    _same(replay_collapses(V, F, collapses), theirs)
    assert calls == [1]
