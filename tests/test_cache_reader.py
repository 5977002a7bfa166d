"""Caches a real DCC wrote (Blender's own Alembic and USD exporters), and bad cache files at the command line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nearrigid.testing.compare import adjusted_rand_index
from pipeline.cli import main
from pipeline.errors import InputError
from pipeline.io import cache_reader
from pipeline.io.cache_reader import read_cache
from pipeline.qa.blender_play import blender_python

HERE = Path(__file__).resolve().parent
BLENDER_CACHES = HERE.parent / "scripts" / "benchlib" / "blender_caches.py"
#: Every 4th frame of horse-gallop: 13 frames, enough to segment the horse, quick to export.
STEP = 4


@pytest.fixture(scope="session")
def blender_horse(shared_data, tmp_path_factory):
    """horse-gallop (every 4th frame) as .npz and as Blender's own .abc and .usdc of it."""
    from pipeline.io.readers import read_animation

    horse = read_animation(shared_data / "horse-gallop")
    base = tmp_path_factory.mktemp("blender_horse")
    npz = base / "horse.npz"
    np.savez(npz, frames=horse.frames[::STEP], faces=horse.faces)
    proc = subprocess.run([str(blender_python()), str(BLENDER_CACHES), str(npz), str(base)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return {"npz": npz, "abc": base / "anim.abc", "usdc": base / "anim.usdc",
            "frames": horse.frames[::STEP], "faces": horse.faces}


def _y_up(X: np.ndarray) -> np.ndarray:
    """What Blender's Alembic export does to its Z-up points: Alembic's Y up, ``x, y, z -> x, z, -y``."""
    return np.stack([X[..., 0], X[..., 2], -X[..., 1]], axis=-1)


def test_blender_alembic_keeps_vertex_order_and_every_frame(blender_horse):
    anim = read_cache(blender_horse["abc"])
    X = blender_horse["frames"]
    assert anim.frames.shape == X.shape
    np.testing.assert_array_equal(anim.faces, blender_horse["faces"])  # winding turned back exactly
    np.testing.assert_allclose(anim.frames, _y_up(X), rtol=0, atol=1e-6)  # float32 in the file
    meta = anim.metadata
    assert (meta["mesh"], meta["fps"], meta["up_axis"]) == ("/horse/horse", 24.0, "Y")
    assert meta["frames"] == [float(f) for f in range(1, len(X) + 1)]


def test_blender_usd_keeps_vertex_order_and_every_frame(blender_horse):
    anim = read_cache(blender_horse["usdc"])
    np.testing.assert_array_equal(anim.faces, blender_horse["faces"])
    np.testing.assert_allclose(anim.frames, blender_horse["frames"], rtol=0, atol=1e-6)
    meta = anim.metadata
    assert (meta["mesh"], meta["up_axis"], meta["meters_per_unit"]) == ("/root/horse/horse", "Z", 1.0)
    assert meta["time_codes"] == [float(f) for f in range(1, len(blender_horse["frames"]) + 1)]
    assert (meta["fps"], meta["time_codes_per_second"]) == (24.0, 24.0)


def test_segmenting_blender_caches_gives_the_npz_labels(blender_horse, tmp_path):
    """Blender's .usdc holds the npz's frames (Z up as given); its .abc holds them turned to Y up.

    The .abc is compared with the npz turned the same way: the segmentation itself is not exactly
    invariant under that rotation (on these 13 frames the turned npz's labels are at ARI 0.98 from
    the untouched npz's; 1.0 on every 3rd frame, 0.993 on every 2nd), which is no reading error.
    """
    y_up = tmp_path / "horse_y_up.npz"
    np.savez(y_up, frames=_y_up(blender_horse["frames"]), faces=blender_horse["faces"])
    labels = {}
    for kind, src in (("npz", blender_horse["npz"]), ("y_up", y_up), ("abc", blender_horse["abc"]),
                      ("usdc", blender_horse["usdc"])):
        out = tmp_path / kind
        assert main(["segment", str(src), "-o", str(out), "-q"]) == 0
        labels[kind] = np.load(out / "labels.npy")
    assert adjusted_rand_index(labels["usdc"], labels["npz"]) >= 0.99
    assert adjusted_rand_index(labels["abc"], labels["y_up"]) >= 0.99
    report = json.loads((tmp_path / "abc" / "report.json").read_text())
    assert report["input"]["cache"]["mesh"] == "/horse/horse"


# ----------------------------------------------------------------------------------------------
# Bad files: one line naming the file, exit 2, no OUTDIR, no traceback
# ----------------------------------------------------------------------------------------------

def _cli_fails(capsys, path, *extra) -> str:
    out = Path(path).parent / "out_never"
    code = main(["segment", str(path), "-o", str(out), "-q", *extra])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith(f"nearrigid: error: {path}: "), err
    assert "Traceback" not in err and not out.exists()
    return lines[0]


def _corrupt(src: Path, dest: Path, cut: float | None = None, flips=()) -> Path:
    data = bytearray(src.read_bytes())
    if cut is not None:
        data = data[:int(len(data) * cut)]
    for pos in flips:
        data[pos % len(data)] ^= 0x10
    dest.write_bytes(bytes(data))
    return dest


@pytest.mark.parametrize("kind", ["abc", "usdc"])
@pytest.mark.parametrize("damage", ["empty", "header", "cut_head", "cut_half", "cut_tail", "flip_head", "flip_index"])
def test_damaged_blender_cache_is_one_line(blender_horse, tmp_path, capsys, kind, damage):
    src = blender_horse[kind]
    dest = tmp_path / f"bad.{kind}"
    size = src.stat().st_size
    if damage == "empty":
        dest.write_bytes(b"")
    elif damage == "header":
        _corrupt(src, dest, flips=[1])
    elif damage.startswith("cut_"):
        _corrupt(src, dest, cut={"cut_head": 0.001, "cut_half": 0.5, "cut_tail": 0.999}[damage])
    elif damage == "flip_head":  # the archive's table of contents: Ogawa's root offset, USDC's TOC offset
        _corrupt(src, dest, flips=[9, 10, 17, 18])
    else:  # a byte of the last part of the file (tables and indices in both formats)
        _corrupt(src, dest, flips=[size - 40, size - 200, size - 1000])
    line = _cli_fails(capsys, dest)
    if damage == "empty":
        assert line.endswith("empty file")


def test_a_flipped_bit_anywhere_reads_or_is_one_error(blender_horse, tmp_path):
    """Random damage: the reader returns an animation or raises InputError, nothing else, never hangs.

    (A flip inside the points themselves changes a coordinate and cannot be seen: neither format
    checksums its samples.)
    """
    rng = np.random.default_rng(7)
    for kind in ("abc", "usdc"):
        src = blender_horse[kind]
        for k in range(4):
            dest = _corrupt(src, tmp_path / f"r{k}.{kind}", flips=rng.integers(0, src.stat().st_size, 8).tolist())
            try:
                anim = read_cache(dest)
            except InputError as exc:
                assert str(exc).startswith(f"{dest}: ") and "\n" not in str(exc)
            else:
                assert anim.frames.shape == blender_horse["frames"].shape


def test_text_that_is_not_usd_is_one_line(tmp_path, capsys):
    path = tmp_path / "scene.usda"
    path.write_text("#usda 1.0\n(\n  upAxis = \n def Mesh \"m\" {{{ \n")
    assert "cannot read it as USD" in _cli_fails(capsys, path)
    other = tmp_path / "notes.usd"
    other.write_text("hello\n")
    assert "does not start with 'PXR-USDC' (crate) or '#usda' (text)" in _cli_fails(capsys, other)
    abc = tmp_path / "notes.abc"
    abc.write_text("hello\n")
    assert "not an Alembic (Ogawa) archive" in _cli_fails(capsys, abc)
    hdf5 = tmp_path / "old.abc"
    hdf5.write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(100))
    assert "an HDF5 Alembic archive; only Ogawa archives are read" in _cli_fails(capsys, hdf5)


def test_no_mesh_is_one_line(tmp_path, capsys):
    from pxr import Usd, UsdGeom
    from alembic3d import Abc, AbcGeom

    usd = tmp_path / "empty.usda"
    stage = Usd.Stage.CreateNew(str(usd))
    UsdGeom.Xform.Define(stage, "/root")
    stage.GetRootLayer().Save()
    assert _cli_fails(capsys, usd).endswith("no polygon mesh in this file")
    abc = tmp_path / "empty.abc"
    archive = Abc.OArchive(str(abc))
    AbcGeom.OXform(archive.getTop(), "root")
    del archive
    assert _cli_fails(capsys, abc).endswith("no polygon mesh in this file")


def test_two_meshes_and_a_topology_change_at_the_command_line(tmp_path, capsys):
    from helpers import CCW, square_frames, usd_mesh, usd_stage

    two = tmp_path / "two.usda"
    stage = usd_stage(two)
    usd_mesh(stage, "/a", square_frames(2), [3, 3], CCW)
    usd_mesh(stage, "/b", square_frames(2), [3, 3], CCW)
    stage.GetRootLayer().Save()
    assert _cli_fails(capsys, two).endswith("2 animated meshes: /a, /b; pick one with --mesh PATH")
    assert _cli_fails(capsys, two, "--mesh", "/c").endswith("no mesh '/c' here; its meshes are: /a, /b")
    topo = tmp_path / "topo.usda"
    stage = usd_stage(topo)
    usd_mesh(stage, "/a", square_frames(2), [3, 3], [CCW, CCW[::-1]])
    stage.GetRootLayer().Save()
    assert "/a: sample 1 (time code 2.0): the faces differ" in _cli_fails(capsys, topo)


def test_mesh_with_an_input_that_is_not_a_cache_is_refused(tmp_path, capsys):
    npz = tmp_path / "a.npz"
    np.savez(npz, frames=np.zeros((2, 3, 3)), faces=np.array([[0, 1, 2]]))
    assert "--mesh /a picks a mesh inside an .abc or .usd file" in _cli_fails(capsys, npz, "--mesh", "/a")


@pytest.mark.parametrize("how", ["segfault", "abort", "exit_silently", "hang"])
def test_a_crashing_library_is_one_line(tmp_path, capsys, monkeypatch, how):
    """A corrupt file that crashes the C++ library kills only the reading child: one line, exit 2."""
    from helpers import CCW, square_frames, usd_mesh, usd_stage

    path = tmp_path / "fine.usda"
    stage = usd_stage(path)
    usd_mesh(stage, "/a", square_frames(2), [3, 3], CCW)
    stage.GetRootLayer().Save()
    body = {"segfault": "import ctypes; ctypes.string_at(0)",
            "abort": "import os, sys; sys.stderr.write('libfoo: assertion failed\\n'); sys.stderr.flush(); os.abort()",
            "exit_silently": "import os; os._exit(0)", "hang": "import time; time.sleep(600)"}[how]
    monkeypatch.setattr(cache_reader, "_child_command", lambda kind, p, mesh: [sys.executable, "-c", body])
    monkeypatch.setattr(cache_reader, "STALL_SECONDS", 2.0)
    line = _cli_fails(capsys, path)
    if how == "hang":
        assert line.endswith("the reader sent nothing for 2 s and was stopped; is the file damaged?")
        return
    assert "the reader " in line and "is it cut off or corrupted?" in line
    if how == "segfault":
        assert "crashed (signal 11)" in line
    if how == "abort":
        assert "crashed (signal 6)" in line and line.endswith("its last message: libfoo: assertion failed")


def test_the_child_reads_in_a_clean_environment(monkeypatch):
    """The child finds this checkout's pipeline first and runs single-threaded BLAS."""
    env = cache_reader._child_env()
    assert env["PYTHONPATH"].split(os.pathsep)[0] == str(HERE.parent)
    assert env["OPENBLAS_NUM_THREADS"] == "1"
