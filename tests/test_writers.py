"""pipeline.io.writers: atomic writes, and every format reads back with its order intact."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from pipeline.io import writers
from pipeline.io.readers import read_animation, read_mesh
from pipeline.io.writers import (atomic_open, atomic_write_text, write_animation, write_json,
                              write_labels_txt, write_npy, write_npz, write_obj, write_ply)


def random_mesh(n=40, m=70, seed=0):
    rng = np.random.default_rng(seed)
    V = rng.normal(size=(n, 3)) * np.array([1e-3, 1.0, 1e4])
    F = rng.integers(0, n, size=(m, 3))
    return V, F


def listing(folder: Path):
    return sorted(p.name for p in folder.iterdir())


# --------------------------------------------------------------------------------------------
# Atomicity
# --------------------------------------------------------------------------------------------

def test_atomic_write_leaves_only_the_target(tmp_path):
    target = tmp_path / "sub" / "out.bin"
    with atomic_open(target, "wb") as f:
        f.write(b"abc")
    assert target.read_bytes() == b"abc"
    atomic_write_text(tmp_path / "t.txt", "h\u00e9\n")
    assert (tmp_path / "t.txt").read_bytes() == "h\u00e9\n".encode()
    assert listing(tmp_path) == ["sub", "t.txt"] and listing(tmp_path / "sub") == ["out.bin"]
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask


def test_failure_mid_write_leaves_no_target_and_no_temp(tmp_path):
    target = tmp_path / "out.bin"
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_open(target) as f:
            f.write(b"half")
            raise RuntimeError("boom")
    assert listing(tmp_path) == []


def test_failure_keeps_the_old_content(tmp_path):
    target = atomic_write_text(tmp_path / "report.json", "old\n")
    with pytest.raises(RuntimeError):
        with atomic_open(target, "w") as f:
            f.write("new")
            raise RuntimeError
    assert target.read_text() == "old\n" and listing(tmp_path) == ["report.json"]


def test_failing_replace_and_failing_serialiser_leave_nothing(tmp_path, monkeypatch):
    def no_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(writers.os, "replace", no_replace)
    with pytest.raises(OSError, match="No space left"):
        write_json(tmp_path / "a.json", {"x": 1})
    assert listing(tmp_path) == []
    monkeypatch.undo()

    def half_save(f, arr, allow_pickle=False):
        f.write(b"\x93NUMPY partial")
        raise MemoryError("out of memory")

    monkeypatch.setattr(writers.np, "save", half_save)
    with pytest.raises(MemoryError):
        write_npy(tmp_path / "a.npy", np.arange(5))
    assert listing(tmp_path) == []


class FailingFile:
    """Wraps a real file; the ``fail_at``-th ``write`` raises like a full disk."""

    def __init__(self, f, fail_at):
        self.f, self.fail_at, self.writes = f, fail_at, 0

    def write(self, data):
        self.writes += 1
        if self.writes == self.fail_at:
            self.f.write(data[: len(data) // 2])  # half of it reaches the temporary file
            raise OSError(28, "No space left on device")
        return self.f.write(data)

    def __getattr__(self, name):
        return getattr(self.f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()
        return False


@pytest.mark.parametrize("fail_at", [1, 2, 3])
def test_ply_failure_mid_write_leaves_no_file(tmp_path, monkeypatch, fail_at):
    V, F = random_mesh()
    real_fdopen = os.fdopen
    monkeypatch.setattr(writers.os, "fdopen", lambda fd, mode, **kw: FailingFile(real_fdopen(fd, mode, **kw), fail_at))
    with pytest.raises(OSError, match="No space left"):
        write_ply(tmp_path / "m.ply", V, F)  # header, vertex block, face block: three writes
    assert listing(tmp_path) == []


def test_inputs_are_not_modified(tmp_path):
    V, F = random_mesh()
    V0, F0 = V.copy(), F.copy()
    frames = np.stack([V, V + 1])
    write_obj(tmp_path / "a.obj", V, F)
    write_ply(tmp_path / "a.ply", V, F, face_colors=np.full((len(F), 3), 0.5))
    write_animation(tmp_path / "anim", frames, F)
    np.testing.assert_array_equal(V, V0)
    np.testing.assert_array_equal(F, F0)
    np.testing.assert_array_equal(frames[0], V0)


# --------------------------------------------------------------------------------------------
# Formats
# --------------------------------------------------------------------------------------------

def test_obj_round_trip_is_exact(tmp_path):
    V, F = random_mesh()
    V[0] = [1e-300, -0.0, 1e300]
    path = write_obj(tmp_path / "m.obj", V, F, header="made by a test\nsecond line")
    assert path.read_text().startswith("# made by a test\n# second line\nv ")
    V2, F2 = read_mesh(path)
    np.testing.assert_allclose(V2, V, rtol=0, atol=0)
    np.testing.assert_array_equal(F2, F)
    V3, _ = read_mesh(write_obj(tmp_path / "p.obj", V, F, precision=6))
    np.testing.assert_allclose(V3, V, rtol=1e-5, atol=0)
    assert not np.array_equal(V3, V)


def read_ply_records(path: Path, vertex_dtype, face_dtype, n, m):
    data = path.read_bytes()
    body = data.index(b"end_header\n") + len(b"end_header\n")
    v = np.frombuffer(data, dtype=vertex_dtype, count=n, offset=body)
    f = np.frombuffer(data, dtype=face_dtype, count=m, offset=body + n * np.dtype(vertex_dtype).itemsize)
    assert body + n * np.dtype(vertex_dtype).itemsize + m * np.dtype(face_dtype).itemsize == len(data)
    return v, f


def test_ply_round_trip_keeps_vertex_order_and_colours(tmp_path):
    import open3d as o3d

    V, F = random_mesh(n=60, m=100, seed=4)
    rng = np.random.default_rng(5)
    face_rgb = rng.integers(0, 256, size=(100, 3)).astype(np.uint8)
    vertex_rgb = rng.random((60, 3))
    path = write_ply(tmp_path / "m.ply", V, F, face_colors=face_rgb, vertex_colors=vertex_rgb)

    V2, F2 = read_mesh(path)  # own reader
    np.testing.assert_allclose(V2, V, rtol=1e-7, atol=0)  # float32 coordinates
    np.testing.assert_array_equal(F2, F)

    mesh = o3d.io.read_triangle_mesh(str(path))  # and Open3D agrees on the order
    np.testing.assert_allclose(np.asarray(mesh.vertices), V, rtol=1e-7, atol=0)
    np.testing.assert_array_equal(np.asarray(mesh.triangles), F)
    np.testing.assert_allclose(np.asarray(mesh.vertex_colors), np.round(vertex_rgb * 255) / 255, rtol=0, atol=1e-12)

    vdt = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    fdt = [("n", "u1"), ("idx", "<i4", (3,)), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    v, f = read_ply_records(path, vdt, fdt, 60, 100)
    np.testing.assert_array_equal(np.stack([f["red"], f["green"], f["blue"]], axis=1), face_rgb)
    np.testing.assert_array_equal(f["n"], 3)
    np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], axis=1), np.round(vertex_rgb * 255))

    V3, F3 = read_mesh(write_ply(tmp_path / "d.ply", V, F, double=True))
    np.testing.assert_allclose(V3, V, rtol=0, atol=0)
    np.testing.assert_array_equal(F3, F)


def test_ply_rejects_bad_colours(tmp_path):
    V, F = random_mesh()
    with pytest.raises(ValueError, match=r"face_colors: expected shape \(70, 3\)"):
        write_ply(tmp_path / "a.ply", V, F, face_colors=np.zeros((69, 3)))
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        write_ply(tmp_path / "a.ply", V, F, vertex_colors=np.full((40, 3), 2.0))
    assert listing(tmp_path) == []


def test_animation_obj_folder_and_npz(tmp_path):
    V, F = random_mesh()
    frames = np.stack([V, V * 2, V + 3])
    paths = write_animation(tmp_path / "anim", frames, F, ["rest", "pose/1", "pose 2"])
    assert [p.name for p in paths] == ["rest.obj", "pose_1.obj", "pose_2.obj"]
    anim = read_animation(tmp_path / "anim")
    assert anim.frame_names == ["rest", "pose_1", "pose_2"]
    np.testing.assert_allclose(anim.frames, frames, rtol=0, atol=0)
    np.testing.assert_array_equal(anim.faces, F)

    [npz] = write_animation(tmp_path / "x.npz", frames, F, fmt="npz")
    assert npz == tmp_path / "x.npz"
    back = read_animation(npz)
    np.testing.assert_allclose(back.frames, frames, rtol=0, atol=0)
    assert back.frame_names == ["0000", "0001", "0002"]
    with pytest.raises(ValueError, match="must be unique"):
        write_animation(tmp_path / "dup", frames, F, ["a", "b", "A"])
    with pytest.raises(ValueError, match="expected 3 names"):
        write_animation(tmp_path / "dup", frames, F, ["a"])
    assert not (tmp_path / "dup").exists()


def test_animation_warns_when_read_back_would_reorder(tmp_path, caplog):
    V, F = random_mesh()
    frames = np.stack([V, V + 1])
    with caplog.at_level("WARNING", logger="pipeline.io.writers"):
        write_animation(tmp_path / "anim", frames, F, ["b", "a"])
    assert "needs reference=b.obj" in caplog.text
    anim = read_animation(tmp_path / "anim", reference="b.obj")
    np.testing.assert_allclose(anim.frames, frames, rtol=0, atol=0)


def test_json_npz_npy_labels(tmp_path):
    payload = {"k": np.int64(3), "x": np.float32(0.5), "bad": float("nan"), "arr": np.arange(3), "ok": np.bool_(True),
               "path": tmp_path / "p", "nested": [{"inf": np.inf}]}
    path = write_json(tmp_path / "r.json", payload)
    text = path.read_text()
    assert text.endswith("}\n")
    assert json.loads(text) == {"k": 3, "x": 0.5, "bad": None, "arr": [0, 1, 2], "ok": True,
                                "path": str(tmp_path / "p"), "nested": [{"inf": None}]}
    with pytest.raises(TypeError, match="cannot serialise"):
        write_json(tmp_path / "s.json", {"s": {1, 2}})
    assert not (tmp_path / "s.json").exists()

    labels = np.array([2, 0, 1, 1], dtype=np.int64)
    assert write_labels_txt(tmp_path / "l.txt", labels).read_text() == "2\n0\n1\n1\n"
    np.testing.assert_array_equal(np.loadtxt(tmp_path / "l.txt", dtype=np.int64), labels)
    with pytest.raises(ValueError, match="1-D integer"):
        write_labels_txt(tmp_path / "f.txt", np.array([0.5]))

    a = np.arange(12.0).reshape(3, 4)
    np.testing.assert_array_equal(np.load(write_npy(tmp_path / "a.npy", a)), a)
    for compress in (False, True):
        with np.load(write_npz(tmp_path / f"z{compress}.npz", {"a": a, "l": labels}, compress=compress)) as z:
            np.testing.assert_array_equal(z["a"], a)
            np.testing.assert_array_equal(z["l"], labels)
    assert not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())


@pytest.mark.parametrize("values", [[], [0], [7, 0, 12, 3], [-1, 0, 9, 10, 99, 100, -100, 2 ** 62, -2 ** 62],
                                    [2 ** 63 - 1, -2 ** 63, 5], "random"])
def test_labels_txt_is_python_formatting_byte_for_byte(tmp_path, values):
    """The digit-by-digit writer against ``f"{v}\\n"``, including the int64 extremes (formatted by Python)."""
    if values == "random":
        values = np.random.default_rng(0).integers(-10 ** 15, 10 ** 15, 5000)
    arr = np.asarray(values, dtype=np.int64)
    path = write_labels_txt(tmp_path / "l.txt", arr)
    assert path.read_bytes() == "".join(f"{v}\n" for v in arr.tolist()).encode()
    for dtype in (np.int32, np.uint8):
        small = np.arange(300, dtype=np.int64) % 200
        assert write_labels_txt(tmp_path / "s.txt", small.astype(dtype)).read_bytes() == \
            "".join(f"{v}\n" for v in small.tolist()).encode()
