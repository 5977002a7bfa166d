import numpy as np

import nearrigid
from nearrigid import deformation_distance, deformation_gradients, dual_graph, pool_deformation
from helpers import subdivide



def test_identity_pooling_reproduces_the_fine_quantities(chain):
    X, F = chain.frames, chain.faces
    g = dual_graph(X[0], F)
    pooled = pool_deformation(X, F, g, np.arange(len(F)))
    np.testing.assert_allclose(pooled.coarse_gradients, deformation_gradients(X, F), atol=1e-12)
    np.testing.assert_allclose(pooled.fine_D, deformation_distance(X, F, g), rtol=1e-12)
    np.testing.assert_allclose(pooled.coarse_D, pooled.fine_D, rtol=1e-12)


def test_pooling_onto_parents_of_a_subdivision(two_bone):
    X, F = two_bone.frames, two_bone.faces
    X2, F2, parent = subdivide(X, F)
    coarse = dual_graph(X[0], F)
    pooled = pool_deformation(X2, F2, coarse, parent)
    # Children of a parent are mapped by the parent's affine map: their mean is the parent's.
    np.testing.assert_allclose(pooled.coarse_gradients, deformation_gradients(X, F), atol=1e-9)
    # A coarse edge is at least as deforming as any fine edge inside or across its two faces.
    fine = pooled.fine_graph
    a, b = parent[fine.pairs[:, 0]], parent[fine.pairs[:, 1]]
    key = {tuple(p): k for k, p in enumerate(coarse.pairs.tolist())}
    for e in np.flatnonzero(a != b)[:200]:
        k = key[tuple(sorted((int(a[e]), int(b[e]))))]
        assert pooled.coarse_D[k] >= pooled.fine_D[e] - 1e-12
    # The joint sits where the fine D peaks: the coarse D peaks on the same coarse edges.
    top_fine = parent[fine.pairs[np.argmax(pooled.fine_D)]]
    assert set(top_fine.tolist()) & set(coarse.pairs[np.argmax(pooled.coarse_D)].tolist())


def test_segment_accepts_pooled_inputs_and_checks_their_shapes(two_bone):
    X, F = two_bone.frames, two_bone.faces
    g = dual_graph(X[0], F)
    pooled = pool_deformation(X, F, g, np.arange(len(F)))
    seg = nearrigid.segment(X, F, gradients=pooled.coarse_gradients, deformation=pooled.coarse_D)
    ref = nearrigid.segment(X, F)
    np.testing.assert_array_equal(seg.labels, ref.labels)
    import pytest

    with pytest.raises(ValueError, match="gradients"):
        nearrigid.segment(X, F, gradients=pooled.coarse_gradients[:, :-1])
    with pytest.raises(ValueError, match="deformation"):
        nearrigid.segment(X, F, deformation=-pooled.coarse_D)


def test_coarse_face_without_original_faces_takes_its_nearest_faces_gradients(two_bone):
    """No coarse face pools a zero gradient: an empty one copies the original face nearest to it."""
    X, F = two_bone.frames, two_bone.faces
    X2, F2, parent = subdivide(X, F)
    coarse = dual_graph(X[0], F)
    empty = int(np.argmax(coarse.face_area))
    # Hand the empty face's children to a neighbour, as a nearest-face query can.
    neighbour = int(coarse.pairs[np.flatnonzero((coarse.pairs == empty).any(axis=1))[0]].sum() - empty)
    mapping = np.where(parent == empty, neighbour, parent)
    pooled = pool_deformation(X2, F2, coarse, mapping)
    fine = dual_graph(X2[0], F2)
    nearest = int(np.argmin(np.linalg.norm(fine.centroids - coarse.centroids[empty], axis=1)))
    np.testing.assert_allclose(pooled.coarse_gradients[:, empty], deformation_gradients(X2, F2)[:, nearest], atol=1e-12)
    assert np.all(np.linalg.norm(pooled.coarse_gradients, axis=(2, 3)) > 0.5)


def test_two_streaming_threads_give_the_one_thread_result_bit_for_bit(two_bone, monkeypatch):
    """Large meshes stream frames on two threads, each with its own running maximum: the same arrays exactly."""
    import nearrigid.paper.pooling as pooling

    X, F = two_bone.frames, two_bone.faces
    X2, F2, parent = subdivide(X, F)
    coarse = dual_graph(X[0], F)
    one = pool_deformation(X2, F2, coarse, parent, chunk=97)
    monkeypatch.setattr(pooling, "PARALLEL_FRAME_FACES", 0)
    monkeypatch.setattr("nearrigid.rotations._threads", lambda n: 2)
    ticks = []
    two = pool_deformation(X2, F2, coarse, parent, chunk=97, progress=lambda i, n: ticks.append((i, n)))
    assert ticks == [(t + 1, len(X2)) for t in range(len(X2))]
    for a, b in ((one.fine_D, two.fine_D), (one.coarse_gradients, two.coarse_gradients), (one.coarse_D, two.coarse_D)):
        assert np.array_equal(a, b)
