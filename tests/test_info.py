"""pipeline.info.mesh_info on meshes whose answers are known by hand."""

from __future__ import annotations

import json

import numpy as np
import pytest

from helpers import SHARED_DATA
from pipeline.animation import Animation
from pipeline.info import format_mesh_info, mesh_info
from pipeline.io.readers import read_animation

DATA = SHARED_DATA

# Part A: three triangles on the edge (0, 1), a non-manifold fin.
# Part B: triangle (5, 6, 7) and a "bowtie" triangle (7, 8, 9) touching it only at vertex 7.
# Vertex 10 is in no face.
V = np.array([
    [0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0], [0.5, 0, 1],
    [3, 0, 0], [4, 0, 0], [3.5, 1, 0], [3, 2, 0], [4, 2, 0],
    [9, 9, 9],
], dtype=float)
F = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4], [5, 6, 7], [7, 8, 9]])


def test_known_mesh():
    shift = np.array([0.0, 0.0, 3.0])
    anim = Animation(np.stack([V, V + shift]), F)
    info = mesh_info(anim)
    assert (info["frames"], info["vertices"], info["faces"]) == (2, 11, 5)
    assert info["edges"] == 13                    # 7 in part A, 3 + 3 in part B
    assert info["non_manifold_edges"] == 1        # (0, 1) has three faces
    assert info["boundary_edges"] == 12           # every other edge has one face
    assert info["components"] == 2                # A, and B joined through vertex 7
    assert info["edge_components"] == 3           # the bowtie splits when only edges connect
    assert info["unreferenced_vertices"] == 1
    assert info["duplicate_faces"] == 0 and info["degenerate_faces"] == 0
    assert info["watertight"] is False
    np.testing.assert_allclose(info["bbox_min"], [0, -1, 0], rtol=0, atol=0)
    np.testing.assert_allclose(info["bbox_max"], [9, 9, 9], rtol=0, atol=0)
    np.testing.assert_allclose(info["bbox_diagonal"], np.sqrt(81 + 100 + 81), rtol=1e-12)
    np.testing.assert_allclose(info["bbox_diagonal_all_frames"], np.sqrt(81 + 100 + 144), rtol=1e-12)
    np.testing.assert_allclose(info["max_displacement"], 3 / np.sqrt(262), rtol=1e-12)
    json.dumps(info)  # plain values only
    text = format_mesh_info(info, "known")
    assert text.startswith("known: 2 frames, 11 vertices, 5 faces") and "non-manifold edges: 1" in text


def test_closed_mesh_duplicates_and_degenerates():
    tet_v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0.5, 0, 0]], dtype=float)
    tet_f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    closed = mesh_info(Animation(tet_v[None, :4], tet_f))
    assert closed["watertight"] is True and closed["boundary_edges"] == 0 and closed["edges"] == 6
    assert closed["components"] == 1 and closed["max_displacement"] == 0.0
    # A repeated face (reversed orientation) and a collinear sliver on the edge (0, 1).
    extra = np.vstack([tet_f, [[1, 2, 0]], [[0, 4, 1]]])
    info = mesh_info(Animation(tet_v[None], extra))
    assert info["duplicate_faces"] == 1
    assert info["degenerate_faces"] == 1
    assert info["non_manifold_edges"] == 3  # (0,1), (0,2), (1,2) gain the copy, (0,1) also the sliver
    assert info["boundary_edges"] == 2  # the sliver's (0,4) and (4,1)
    assert info["watertight"] is False


@pytest.mark.parametrize("folder, boundary, watertight", [("lion-poses", 0, True)])
def test_real_mesh(folder, boundary, watertight):
    info = mesh_info(read_animation(DATA / folder))
    assert info["components"] == 1 and info["edge_components"] == 1
    assert info["boundary_edges"] == boundary and info["watertight"] is watertight
    assert info["edges"] == info["vertices"] + info["faces"] - 2  # Euler: a closed genus-0 surface
    assert info["max_displacement"] > 0.1


def test_a_mesh_in_unit_coordinates_is_left_as_it_was():
    """Its unit frame is the identity (no copy): the displacement pass must not work in the frames."""
    U = np.array([[-1.0, -1, -1], [1, 1, 1], [1, -1, 0], [0, 1, -1]])
    frames = np.stack([U, U + 0.25, U * 0.5])
    anim = Animation(frames.copy(), np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3]]))
    info = mesh_info(anim)
    np.testing.assert_array_equal(anim.frames, frames)
    np.testing.assert_allclose(info["max_displacement"], 0.25, rtol=1e-12)  # |0.5 U| of (-1, -1, -1) / 2 sqrt(3)
    np.testing.assert_allclose(info["bbox_diagonal_all_frames"], np.linalg.norm([2.25, 2.25, 2.25]), rtol=1e-12)


@pytest.mark.parametrize("n_frames, n_vertices", [(2, 5), (3, 1024), (2, 2049)])
def test_the_bounding_box_of_all_frames_is_the_exact_min_and_max(n_frames, n_vertices):
    """The blocked reduction (rows of 3 x 1024 values, then the rest) against a plain one."""
    from pipeline.info import _extremes

    A = np.random.default_rng(n_vertices).normal(size=(n_frames * n_vertices, 3))
    lo, hi = _extremes(A)
    np.testing.assert_array_equal(lo, A.min(axis=0))
    np.testing.assert_array_equal(hi, A.max(axis=0))
