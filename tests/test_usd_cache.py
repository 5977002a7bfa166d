"""USD stages written here with pxr: transforms per time code, leftHanded, polygons, several meshes, stage metadata."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from nearrigid.testing.compare import adjusted_rand_index
from pipeline.cli import main
from pipeline.errors import InputError
from pipeline.io.cache_reader import read_cache
from pipeline.io.readers import read_animation

from helpers import CCW, SQUARE, square_frames, usd_mesh, usd_stage


def test_transforms_are_applied_per_time_code(tmp_path):
    from pxr import Gf, UsdGeom

    path, T = tmp_path / "chain.usda", 4
    stage = usd_stage(path)
    root = UsdGeom.Xform.Define(stage, "/root")
    arm = UsdGeom.Xform.Define(stage, "/root/arm")
    move, turn = root.AddTranslateOp(), arm.AddRotateZOp()
    for t in range(T):
        move.Set(Gf.Vec3d(float(t), 2.0, 0.0), float(t + 1))
        turn.Set(30.0 * t, float(t + 1))
    X = square_frames(T)
    mesh = usd_mesh(stage, "/root/arm/square", X, [3, 3], CCW)
    mesh.AddScaleOp().Set(Gf.Vec3f(2.0, 2.0, 2.0))
    stage.GetRootLayer().Save()
    anim = read_cache(path)
    want = []
    for t in range(T):  # column vectors: root translation . arm rotation . mesh scale . p
        a = np.radians(30.0 * t)
        R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        want.append((2.0 * X[t]) @ R.T + [t, 2.0, 0.0])
    np.testing.assert_allclose(anim.frames, np.stack(want), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(anim.faces, CCW)
    assert anim.metadata["time_codes"] == [1.0, 2.0, 3.0, 4.0] and anim.frame_names == ["1", "2", "3", "4"]


def test_unsampled_points_under_animated_transforms_take_their_time_codes(tmp_path):
    from pxr import Gf, UsdGeom

    path = tmp_path / "rigid.usda"
    stage = usd_stage(path)
    op = UsdGeom.Xform.Define(stage, "/root").AddTranslateOp()
    for code in (10.0, 12.0, 14.0):
        op.Set(Gf.Vec3d(0.0, code, 0.0), code)
    usd_mesh(stage, "/root/square", SQUARE[None], [3, 3], CCW)
    stage.GetRootLayer().Save()
    anim = read_cache(path)
    np.testing.assert_allclose(anim.frames, np.stack([SQUARE + [0.0, c, 0.0] for c in (10, 12, 14)]), atol=1e-6)


def test_left_handed_orientation_is_turned_round(tmp_path):
    path = tmp_path / "left.usda"
    stage = usd_stage(path)
    usd_mesh(stage, "/square", square_frames(2), [3, 3], CCW[:, ::-1], left=True)
    stage.GetRootLayer().Save()
    anim = read_cache(path)
    np.testing.assert_array_equal(anim.faces, CCW)
    assert anim.metadata["winding"] == "clockwise"


@pytest.mark.parametrize("counts, corners", [([4], [0, 1, 2, 3]), ([3, 5], [0, 1, 2, 0, 1, 2, 3, 4])])
def test_polygons_are_refused_as_the_obj_reader_refuses_them(tmp_path, counts, corners):
    path = tmp_path / "poly.usdc"
    stage = usd_stage(path)
    pts = np.vstack([SQUARE, [[0.5, 1.5, 0.0]]])
    usd_mesh(stage, "/poly", np.stack([pts, pts + 1]), counts, np.array(corners))
    stage.GetRootLayer().Save()
    with pytest.raises(InputError) as err:
        read_cache(path)
    k = int(np.argmax(np.array(counts) != 3))
    assert str(err.value) == (f"{path}: polygon {k} has {counts[k]} vertices; only triangles are supported "
                              f"(triangulate the mesh first)")


def _three_meshes(path):
    stage = usd_stage(path)
    usd_mesh(stage, "/a/walk", square_frames(3), [3, 3], CCW)
    usd_mesh(stage, "/b/run", square_frames(3) * 2, [3, 3], CCW)
    usd_mesh(stage, "/ground", (SQUARE * 9)[None], [3, 3], CCW)
    stage.GetRootLayer().Save()


def test_several_meshes_need_mesh(tmp_path, capsys):
    path = tmp_path / "three.usda"
    _three_meshes(path)
    with pytest.raises(InputError) as err:
        read_cache(path)
    assert str(err.value) == f"{path}: 2 animated meshes: /a/walk, /b/run; pick one with --mesh PATH"
    np.testing.assert_allclose(read_cache(path, mesh="/b/run").frames, square_frames(3) * 2, atol=1e-6)
    assert read_cache(path, mesh="/ground").n_frames == 1
    assert main(["info", str(path), "--mesh", "/b/run", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert (info["frames"], info["cache"]["mesh"]) == (3, "/b/run")


def test_topology_change_names_the_sample(tmp_path):
    path = tmp_path / "topo.usda"
    stage = usd_stage(path)
    usd_mesh(stage, "/square", square_frames(3), [3, 3], [CCW, CCW, np.array([[0, 1, 3], [1, 2, 3]])])
    stage.GetRootLayer().Save()
    with pytest.raises(InputError, match=r"/square: sample 2 \(time code 3\.0\): the faces differ from sample 0's"):
        read_cache(path)


@pytest.fixture(scope="module")
def quadruped8():
    from nearrigid.testing.synthetic import articulated_animation

    return articulated_animation("quadruped", n_frames=8)


def test_segment_records_time_codes_fps_up_axis_and_units(quadruped8, tmp_path):
    """The CLI on a .usdc with two animated meshes: --mesh, the npz's labels, the stage's metadata in report.json."""
    from pipeline.io.writers import write_animation

    path = tmp_path / "quad.usdc"
    stage = usd_stage(path, up="Z", meters=0.01, tcps=48.0, fps=24.0)
    codes = [101.0 + 2 * t for t in range(len(quadruped8.frames))]
    counts = np.full(len(quadruped8.faces), 3)
    usd_mesh(stage, "/rig/body", quadruped8.frames, counts, quadruped8.faces, codes=codes)
    usd_mesh(stage, "/rig/copy", quadruped8.frames + 5.0, counts, quadruped8.faces, codes=codes)
    stage.GetRootLayer().Save()
    npz = write_animation(tmp_path / "quad.npz", quadruped8.frames, quadruped8.faces, fmt="npz")[0]
    assert main(["segment", str(path), "-o", str(tmp_path / "usd"), "-q", "--mesh", "/rig/body"]) == 0
    assert main(["segment", str(npz), "-o", str(tmp_path / "npz"), "-q"]) == 0
    report = json.loads((tmp_path / "usd" / "report.json").read_text())
    cache = report["input"]["cache"]
    assert (cache["format"], cache["mesh"], cache["up_axis"], cache["meters_per_unit"]) == ("usd", "/rig/body", "Z", 0.01)
    assert (cache["time_codes_per_second"], cache["fps"], cache["time_codes"]) == (48.0, 24.0, codes)
    assert report["input"]["frame_names"] == [f"{c:g}" for c in codes]
    a = np.load(tmp_path / "usd" / "labels.npy")
    b = np.load(tmp_path / "npz" / "labels.npy")
    assert adjusted_rand_index(a, b) >= 0.99
    # `export` re-reads the input: the mesh recorded in the report, no --mesh needed.
    assert main(["export", str(tmp_path / "usd"), "-o", str(tmp_path / "quad.glb"), "-q"]) == 0
    assert (tmp_path / "quad.glb").stat().st_size > 0


def test_missing_usd_extra_is_one_line_exit_2(tmp_path, monkeypatch, capsys):
    path = tmp_path / "x.usda"
    stage = usd_stage(path)
    usd_mesh(stage, "/square", square_frames(2), [3, 3], CCW)
    stage.GetRootLayer().Save()
    monkeypatch.setitem(sys.modules, "pxr", None)  # `import pxr` now raises ImportError
    with pytest.raises(InputError) as err:
        read_animation(path)
    assert str(err.value) == f"{path}: reading .usda needs the usd extra: pip install 'nearrigid[usd]'"
    assert main(["segment", str(path), "-o", str(tmp_path / "out"), "-q"]) == 2
    assert capsys.readouterr().err.splitlines() == [f"nearrigid: error: {err.value}"]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("ext", ["usd", "usdc", "usdz"])
def test_every_usd_container_reads_the_same(tmp_path, ext, capsys):
    from pxr import Sdf, UsdUtils

    src = tmp_path / "src.usda"
    stage = usd_stage(src, up="Z", meters=0.1)
    usd_mesh(stage, "/square", square_frames(3), [3, 3], CCW)
    stage.GetRootLayer().Save()
    dest = tmp_path / f"anim.{ext}"
    if ext == "usdz":
        assert UsdUtils.CreateNewUsdzPackage(str(src), str(dest))
    else:
        Sdf.Layer.FindOrOpen(str(src)).Export(str(dest))  # .usd: crate, USD's default
    anim = read_cache(dest)
    np.testing.assert_allclose(anim.frames, square_frames(3), rtol=0, atol=1e-7)
    assert (anim.metadata["up_axis"], anim.metadata["meters_per_unit"]) == ("Z", 0.1)
    assert main(["info", str(dest)]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == ("usd mesh /square: 3 samples (1..3), 24 fps, Z up, "
                                                        "0.1 m per unit")
