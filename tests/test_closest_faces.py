"""pipeline.closest_faces: libigl's closest faces, the AABB tree built on the faces near the points."""

from __future__ import annotations

import igl
import numpy as np
import pytest

from pipeline import closest_faces as cf


def _sphere(n_sub: int):
    import trimesh

    m = trimesh.creation.icosphere(n_sub)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def _against_igl(P, V, F):
    faces, closest = cf.closest_faces(P, V, F)
    d2, _, expect = igl.point_mesh_squared_distance(P, V, F)
    # the same closest points; a face differs only where two are exactly as close (a shared corner or edge)
    np.testing.assert_array_equal(closest, expect)
    own = np.array([igl.point_mesh_squared_distance(P[i:i + 1], V, F[faces[i]:faces[i] + 1])[0][0] for i in range(len(P))])
    np.testing.assert_allclose(own, d2, rtol=1e-12, atol=0)  # each point's face is at its closest distance
    return faces


@pytest.fixture(scope="module")
def sphere():
    V, F = _sphere(6)  # 81,920 faces
    rng = np.random.default_rng(0)
    V = V * rng.uniform(0.98, 1.02, size=(len(V), 1))  # a bumpy sphere, faces of many sizes
    return V, F


def test_points_near_the_surface_get_libigls_closest_faces(sphere):
    V, F = sphere
    rng = np.random.default_rng(1)
    P = V[rng.choice(len(V), 500)] * rng.uniform(0.995, 1.005, size=(500, 1)) + rng.normal(scale=1e-3, size=(500, 3))
    assert len(cf._near_faces(P, V, F)) < 0.2 * len(F)  # the grid did its work
    faces = _against_igl(P, V, F)
    P_on = V[F[faces[:50]]].mean(axis=1)  # centroids: one closest face each
    np.testing.assert_array_equal(cf.closest_faces(P_on, V, F)[0], igl.point_mesh_squared_distance(P_on, V, F)[1])


def test_points_far_from_the_surface_fall_back_to_the_whole_mesh(sphere):
    V, F = sphere
    P = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.2, -0.1, 0.05]])  # inside and outside, far
    assert cf._near_faces(P, V, F) is None
    _against_igl(P, V, F)


def _grid_mesh(k: int = 110):
    """A flat ``k x k`` vertex grid in the plane z = 0 (2 (k - 1)^2 faces, spacing 1 / (k - 1))."""
    x, y = np.meshgrid(np.linspace(0, 1, k), np.linspace(0, 1, k), indexing="ij")
    V = np.stack([x.ravel(), y.ravel(), np.zeros(k * k)], axis=1)
    i = (np.arange(k - 1)[:, None] * k + np.arange(k - 1)[None]).ravel()
    F = np.concatenate([np.stack([i, i + k, i + 1], 1), np.stack([i + 1, i + k, i + k + 1], 1)])
    return V, F


def test_a_few_points_with_no_face_filed_near_them_scan_the_vertices(monkeypatch):
    """Faces are filed by their box's lower corner: a point 0.6 cells below the plane finds none
    in its own cell or the one below, and takes its bound from every corner."""
    V, F = _grid_mesh()
    assert len(F) >= cf.MIN_FACES
    h = 1 / 109
    rng = np.random.default_rng(3)
    P = np.column_stack([rng.uniform(0.1, 0.9, size=(300, 2)), rng.uniform(0, 0.5 * h, size=300)])
    P[:4, 2] = -0.6 * h  # a corner within sqrt(0.36 + 0.5) h < h: still a bound the grid can use
    assert cf._near_faces(P, V, F) is not None
    _against_igl(P, V, F)
    monkeypatch.setattr(cf, "MAX_LONE_POINTS", 3)
    assert cf._near_faces(P, V, F) is None  # the four points were the lone ones
    _against_igl(P, V, F)


def test_one_face_as_large_as_the_mesh_keeps_the_whole_mesh():
    V, F = _sphere(6)
    V = np.vstack([V, [[-5.0, -5.0, 2.0], [5.0, -5.0, 2.0], [0.0, 5.0, 2.0]]])  # a large roof triangle
    F = np.vstack([F, [[len(V) - 3, len(V) - 2, len(V) - 1]]])
    P = V[:300:3] * 1.01
    _against_igl(P, V, F)


def test_small_meshes_use_libigl_directly():
    V, F = _sphere(3)
    assert len(F) < cf.MIN_FACES
    _against_igl(V[::5] * 1.02, V, F)
