"""pipeline.propagate: nearest coarse face per fine face, and labels carried along it."""

from __future__ import annotations


import igl
import numpy as np
import pytest

from helpers import SHARED_DATA, read_plain_obj, subdivide
from nearrigid.validate import InputError
from pipeline.coarse import simplify_animation
from pipeline.propagate import nearest_faces

DATA = SHARED_DATA


_read_obj = read_plain_obj



@pytest.fixture(scope="module")
def horse():
    V, F = _read_obj(DATA / "horse-gallop" / "horse-gallop.obj")
    assert V.shape == (8431, 3) and F.shape == (16843, 3)
    c = simplify_animation(V[None], F)
    return V, F, c.frames[0], c.faces


def test_mesh_onto_itself_is_the_identity(horse):
    V, F, Vc, Fc = horse
    np.testing.assert_array_equal(nearest_faces(V, F, V, F), np.arange(len(F)))
    np.testing.assert_array_equal(nearest_faces(Vc, Fc, Vc, Fc), np.arange(len(Fc)))


@pytest.mark.parametrize("offset", [0.0, 1e4])
def test_subdivided_children_map_to_their_parent(horse, offset):
    """Far from the origin too: the float32 conversion inside Open3D happens after centring."""
    _, _, Vc, Fc = horse
    Vc = Vc + offset
    Vs, Fs, parent = subdivide(Vc, Fc)
    assert len(Fs) == 4 * len(Fc)
    np.testing.assert_array_equal(nearest_faces(Vs, Fs, Vc, Fc), parent)


def test_subdivide_helper_preserves_the_surface():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    Vs, Fs, parent = subdivide(V, F)
    assert Vs.shape == (10, 3) and Fs.shape == (16, 3)
    area = lambda V, F: 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    np.testing.assert_allclose(np.bincount(parent, weights=area(Vs, Fs)), area(V, F), rtol=1e-12)
    normal = lambda V, F: np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    unit = lambda n: n / np.linalg.norm(n, axis=1, keepdims=True)
    np.testing.assert_allclose(unit(normal(Vs, Fs)), unit(normal(V, F))[parent], atol=1e-12)


def test_labels_follow_the_parent(horse):
    _, _, Vc, Fc = horse
    Vs, Fs, parent = subdivide(Vc, Fc)
    rng = np.random.default_rng(0)
    coarse_labels = rng.integers(0, 12, len(Fc)) * 3 + 5
    # What the pipeline does with the nearest coarse faces: labels[coarse_of_face].
    np.testing.assert_array_equal(coarse_labels[nearest_faces(Vs, Fs, Vc, Fc)], coarse_labels[parent])


def _distance_to_triangles(p, A, B, C):
    """Exact distance from point ``p`` to each triangle (A, B, C): an independent brute force.

    The closest point is the orthogonal projection when it falls inside the triangle, otherwise the
    closest point on one of the three edges.
    """
    n = np.cross(B - A, C - A)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    q = p - np.sum((p - A) * n, axis=1, keepdims=True) * n
    inside = np.ones(len(A), dtype=bool)
    for P0, P1 in ((A, B), (B, C), (C, A)):
        inside &= np.sum(np.cross(P1 - P0, q - P0) * n, axis=1) >= 0
    best = np.where(inside, np.linalg.norm(p - q, axis=1), np.inf)
    for P0, P1 in ((A, B), (B, C), (C, A)):
        e = P1 - P0
        s = np.clip(np.sum((p - P0) * e, axis=1) / np.sum(e * e, axis=1), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(p - (P0 + s[:, None] * e), axis=1))
    return best


def test_horse_fine_faces_find_a_closest_coarse_face(horse):
    """Checked against a brute force over all coarse faces: the chosen face is at the minimal distance."""
    V, F, Vc, Fc = horse
    nearest = nearest_faces(V, F, Vc, Fc)
    assert nearest.shape == (len(F),) and nearest.dtype == np.int64
    assert nearest.min() >= 0 and nearest.max() < len(Fc)
    centroids = V[F].mean(axis=1)
    diag = np.linalg.norm(V.max(axis=0) - V.min(axis=0))
    A, B, C = (Vc[Fc[:, k]] for k in range(3))
    worst = 0.0
    for i in range(0, len(F), 53):
        d = _distance_to_triangles(centroids[i], A, B, C)
        np.testing.assert_allclose(d[nearest[i]], d.min(), rtol=0, atol=1e-9 * diag)
        worst = max(worst, d.min())
    # and the coarse mesh is close everywhere, so nothing is mapped across the body
    assert worst < 0.01 * diag


def test_inputs_are_not_mutated(horse):
    V, F, Vc, Fc = horse
    arrays = [a.copy() for a in (V, F, Vc, Fc)]
    for a in arrays:
        a.setflags(write=False)
    nearest_faces(*arrays)
    for a, b in zip(arrays, (V, F, Vc, Fc)):
        np.testing.assert_array_equal(a, b)


def test_bad_inputs_raise():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2]])
    with pytest.raises(InputError, match="F_coarse"):
        nearest_faces(V, F, V, np.array([[0, 1, 3]]))
    with pytest.raises(InputError, match="V_fine"):
        nearest_faces(np.full((3, 3), np.nan), F, V, F)
