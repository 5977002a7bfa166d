"""Alembic caches written here with alembic3d (PyAlembic): transforms, winding, polygons, several meshes, time."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.errors import InputError
from pipeline.io.cache_reader import read_cache
from pipeline.io.readers import read_animation

TRI = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
#: Two triangles of the unit square, counter-clockwise seen from +Z.
CCW = np.array([[0, 1, 2], [0, 2, 3]])


def _rot_z(a: float) -> np.ndarray:
    """Row-vector 4x4 rotation about Z (``p @ M``)."""
    c, s = np.cos(a), np.sin(a)
    M = np.eye(4)
    M[:2, :2] = [[c, s], [-s, c]]
    return M


def _translate(t) -> np.ndarray:
    M = np.eye(4)
    M[3, :3] = t
    return M


class AbcWriter:
    """A tiny Alembic writer for the tests: xforms and polymeshes sampled at ``fps`` from ``start`` s.

    Objects are named by their full path (``parent`` is one, ``None`` the top) and held here, so
    :meth:`close` lets the archive go once nothing else refers to it.
    """

    def __init__(self, path, fps: float = 24.0, start: float = 0.0):
        from alembic3d import Abc, AbcCoreAbstract

        self.archive = Abc.OArchive(str(path))
        self.ts = self.archive.addTimeSampling(AbcCoreAbstract.TimeSampling(1.0 / fps, start))
        self.keep = {}

    def _parent(self, parent):
        return self.archive.getTop() if parent is None else self.keep[parent]

    def xform(self, parent, name, matrices, inherits=True):
        import imath
        from alembic3d import AbcGeom

        xf = AbcGeom.OXform(self._parent(parent), name, self.ts)
        for M in matrices:
            s = AbcGeom.XformSample()
            s.setMatrix(imath.M44d(*map(float, np.asarray(M, dtype=float).ravel())))
            s.setInheritsXforms(inherits)
            xf.getSchema().set(s)
        self.keep[xf.getFullName()] = xf
        return xf.getFullName()

    def mesh(self, parent, name, frames, counts, indices):
        """``indices``: one array for every sample, or a list of one per sample (a topology change)."""
        import imath
        from alembic3d import AbcGeom

        m = AbcGeom.OPolyMesh(self._parent(parent), name, self.ts)
        per_sample = isinstance(indices, list)
        for k, X in enumerate(frames):
            idx = np.asarray(indices[k] if per_sample else indices).ravel()
            P, I, C = imath.V3fArray(len(X)), imath.IntArray(idx.size), imath.IntArray(len(counts))
            np.asarray(P)[:] = X
            np.asarray(I)[:] = idx
            np.asarray(C)[:] = counts
            m.getSchema().set(AbcGeom.OPolyMeshSchemaSample(P, I, C))
        self.keep[m.getFullName()] = m
        return m.getFullName()

    def close(self):
        self.keep.clear()
        del self.archive


def square_frames(T: int) -> np.ndarray:
    return np.stack([TRI + [0.0, 0.0, 0.25 * t] for t in range(T)])


def test_xform_chain_is_applied_at_every_sample(tmp_path):
    path, T = tmp_path / "chain.abc", 5
    w = AbcWriter(path)
    top = w.xform(None, "root", [_rot_z(0.3 * t) @ _translate([t, 0.0, 0.0]) for t in range(T)])
    scale = np.diag([2.0, 2.0, 2.0, 1.0])
    arm = w.xform(top, "arm", [scale] * T)
    X = square_frames(T)
    w.mesh(arm, "square", X, [3, 3], CCW[:, ::-1])
    w.close()
    anim = read_cache(path)
    # Row vectors: the mesh's own parent first (arm), then the root.
    want = np.stack([(np.c_[X[t], np.ones(4)] @ scale @ _rot_z(0.3 * t) @ _translate([t, 0, 0]))[:, :3]
                     for t in range(T)])
    np.testing.assert_allclose(anim.frames, want, rtol=0, atol=1e-6)
    assert anim.metadata["mesh"] == "/root/arm/square"


def test_a_transform_that_does_not_inherit_stops_the_chain(tmp_path):
    path, T = tmp_path / "noinherit.abc", 3
    w = AbcWriter(path)
    top = w.xform(None, "root", [_translate([10.0, 0.0, 0.0])] * T)
    local = w.xform(top, "local", [_translate([0.0, float(t), 0.0]) for t in range(T)], inherits=False)
    X = square_frames(T)
    w.mesh(local, "square", X, [3, 3], CCW[:, ::-1])
    w.close()
    want = X + np.array([[[0.0, t, 0.0]] for t in range(T)])
    np.testing.assert_allclose(read_cache(path).frames, want, rtol=0, atol=1e-6)


def test_clockwise_winding_becomes_counter_clockwise(tmp_path):
    path = tmp_path / "winding.abc"
    w = AbcWriter(path)
    w.mesh(None, "square", square_frames(2), [3, 3], CCW[:, ::-1])  # Alembic's clockwise order
    w.close()
    anim = read_cache(path)
    np.testing.assert_array_equal(anim.faces, CCW)
    V = anim.frames[0]
    n = np.cross(V[anim.faces[:, 1]] - V[anim.faces[:, 0]], V[anim.faces[:, 2]] - V[anim.faces[:, 0]])
    assert (n[:, 2] > 0).all()


@pytest.mark.parametrize("counts, corners", [([4], [0, 1, 2, 3]), ([3, 5], [0, 1, 2, 0, 1, 2, 3, 4])])
def test_polygons_are_refused_as_the_obj_reader_refuses_them(tmp_path, counts, corners):
    path = tmp_path / "poly.abc"
    w = AbcWriter(path)
    pts = np.vstack([TRI, [[0.5, 1.5, 0.0]]])
    w.mesh(None, "poly", np.stack([pts, pts + 1]), counts, np.array(corners))
    w.close()
    with pytest.raises(InputError) as err:
        read_cache(path)
    k = int(np.argmax(np.array(counts) != 3))
    assert str(err.value) == (f"{path}: polygon {k} has {counts[k]} vertices; only triangles are supported "
                              f"(triangulate the mesh first)")
    obj = tmp_path / "quad.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    with pytest.raises(InputError, match=r"face with 4 vertices; only triangles are supported \(triangulate"):
        read_animation(obj)


def _two_meshes(path, animated_second: bool):
    w = AbcWriter(path)
    w.mesh(None, "moving", square_frames(3), [3, 3], CCW)
    second = square_frames(3) if animated_second else np.stack([TRI + 5.0] * 1)
    w.mesh(w.xform(None, "group", [np.eye(4)]), "other", second, [3, 3], CCW)
    w.close()


def test_the_one_animated_mesh_is_picked_and_mesh_picks_any(tmp_path):
    path = tmp_path / "two.abc"
    _two_meshes(path, animated_second=False)
    assert read_cache(path).metadata["mesh"] == "/moving"
    other = read_cache(path, mesh="/group/other")
    assert other.n_frames == 1
    np.testing.assert_allclose(other.frames[0], TRI + 5.0, atol=0)
    with pytest.raises(InputError, match=r"no mesh '/nope' here; its meshes are: /moving, /group/other"):
        read_cache(path, mesh="/nope")


def test_two_animated_meshes_without_mesh_is_one_line_listing_them(tmp_path):
    path = tmp_path / "two.abc"
    _two_meshes(path, animated_second=True)
    with pytest.raises(InputError) as err:
        read_cache(path)
    assert str(err.value) == f"{path}: 2 animated meshes: /moving, /group/other; pick one with --mesh PATH"


def test_topology_change_names_the_sample(tmp_path):
    path = tmp_path / "topo.abc"
    w = AbcWriter(path)
    other = np.array([[0, 1, 3], [1, 2, 3]])
    w.mesh(None, "square", square_frames(4), [3, 3], [CCW, CCW, other, CCW])
    w.close()
    with pytest.raises(InputError) as err:
        read_cache(path)
    assert "/square: sample 2 (time 0.0833333 s): the faces differ from sample 0's (topology change)" in str(err.value)


def test_times_and_fps_are_recorded(tmp_path):
    path = tmp_path / "time.abc"
    w = AbcWriter(path, fps=30.0, start=0.5)
    w.mesh(None, "square", square_frames(4), [3, 3], CCW)
    w.close()
    anim = read_cache(path)
    meta = anim.metadata
    np.testing.assert_allclose(meta["times"], 0.5 + np.arange(4) / 30.0, rtol=0, atol=1e-12)
    assert meta["fps"] == pytest.approx(30.0, rel=1e-12)
    assert meta["frames"] == [15.0, 16.0, 17.0, 18.0] and anim.frame_names == ["15", "16", "17", "18"]
    assert (meta["format"], meta["up_axis"], meta["meters_per_unit"]) == ("alembic", "Y", None)
    np.testing.assert_allclose(anim.frames, square_frames(4), rtol=0, atol=1e-7)


def test_missing_alembic_extra_is_one_line_exit_2(tmp_path, monkeypatch, capsys):
    path = tmp_path / "x.abc"
    w = AbcWriter(path)
    w.mesh(None, "square", square_frames(2), [3, 3], CCW)
    w.close()
    monkeypatch.setitem(sys.modules, "alembic3d", None)  # `import alembic3d` now raises ImportError
    with pytest.raises(InputError) as err:
        read_animation(path)
    assert str(err.value) == f"{path}: reading .abc needs the alembic extra: pip install 'nearrigid[alembic]'"
    out = tmp_path / "out"
    assert main(["segment", str(path), "-o", str(out), "-q"]) == 2
    assert capsys.readouterr().err.splitlines() == [f"nearrigid: error: {err.value}"]
    assert not out.exists()
