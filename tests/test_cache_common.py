"""The mesh choice and the world-space map the Alembic and USD readers share."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.io.cache_common import CacheProblem, choose_mesh, world_points


def test_choose_mesh():
    one = [("/a", False)]
    assert choose_mesh(one, None) == "/a"
    mixed = [("/a", False), ("/b", True), ("/c", False)]
    assert choose_mesh(mixed, None) == "/b" and choose_mesh(mixed, "/c") == "/c"
    with pytest.raises(CacheProblem, match=r"^2 animated meshes: /a, /b; pick one with --mesh PATH$"):
        choose_mesh([("/a", True), ("/b", True)], None)
    with pytest.raises(CacheProblem, match=r"^2 meshes, none animated: /a, /b; pick one"):
        choose_mesh([("/a", False), ("/b", False)], None)
    with pytest.raises(CacheProblem, match=r"^no polygon mesh in this file$"):
        choose_mesh([], None)
    many = [(f"/m{i}", False) for i in range(10)]
    with pytest.raises(CacheProblem, match=r"no mesh '/x' here; its meshes are: /m0, .*, /m7 \.\.\. \(10 meshes\)$"):
        choose_mesh(many, "/x")


def test_world_points_uses_row_vectors():
    P = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]], dtype=np.float32)
    M = np.eye(4)
    M[:3, :3] = [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # p @ M: x axis -> y axis
    M[3, :3] = [10.0, 0.0, 5.0]
    X = world_points(P, M)
    assert X.dtype == np.float64 and X.flags.c_contiguous
    np.testing.assert_allclose(X, [[10.0, 1.0, 5.0], [8.0, 0.0, 5.0]], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(world_points(P, np.eye(4)), P.astype(np.float64))
