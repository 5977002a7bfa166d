"""A seeded fuzz of every reader: damaged bytes read the clean mesh or are one InputError naming the file.

For each format a small valid file (a 2 x 2 grid, coordinates exact in float32) is damaged in
the ways files are: a UTF-8 byte-order mark, CR-only and CRLF line ends, NUL bytes, truncation at
several offsets, counts and shapes no file holds, random bytes changed. Each case must either read
exactly the clean file's mesh or raise ``pipeline.errors.InputError`` whose one line starts with
the file's path; anything else (another exception, a different mesh, a hang) fails.

Random changes use bytes that are no part of the format's content (control bytes, non-ASCII,
punctuation the formats never use) in text and in binary headers: a digit turned into another
digit is a different mesh, not a damaged one. Binary PLY, STL and pc2 data are not changed (they
carry no checksum: a flipped coordinate is a valid file); ``.npz`` is changed anywhere (the zip's
CRC-32 covers its arrays). Alembic / USD caches are read by a child process each (about a second),
so they get a few cases; ``tests/test_cache_reader.py`` damages real Blender caches further.
"""

from __future__ import annotations

import io
import re
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from helpers import (grid, off_bytes, one_error_line, ply_bytes, run, stl_ascii_bytes, stl_binary_bytes, usd_mesh,
                     usd_stage)
from pipeline.errors import InputError
from pipeline.io.readers import read_animation, read_mesh

BOM = b"\xef\xbb\xbf"
#: Bytes no format here uses as content: control bytes, non-ASCII, unused punctuation.
FOREIGN = np.array([0, 1, 7, 8, 11, 12, 27, 127, 128, 160, 194, 226, 239, 255] + [ord(c) for c in "@!$%&?~`|^"],
                   dtype=np.uint8)
CUTS = (1, 0.1, 0.33, 0.5, 0.9, -1)


def _mesh():
    V, F, _, _ = grid(2, 2)
    rng = np.random.default_rng(24)
    return V + rng.integers(-64, 64, V.shape) / 64.0, F  # exact in float32 and in short decimal text


V0, F0 = _mesh()
FRAMES = np.stack([V0 + t * np.array([0.25, -0.5, 0.125]) for t in range(3)])


def _obj(V, F) -> bytes:
    return (b"# fuzz grid\no grid\n" + "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in V.tolist()).encode()
            + b"vn 0 0 1\n" + "".join(f"f {a + 1}//1 {b + 1}//1 {c + 1}//1\n" for a, b, c in F.tolist()).encode())


def _npz(frames, F, compression) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=compression) as zf:
        for name, array in (("frames", frames), ("faces", F), ("frame_names", np.array(["rest", "a", "b"]))):
            member = io.BytesIO()
            np.save(member, array)
            zf.writestr(name + ".npy", member.getvalue())
    return out.getvalue()


def _pc2(samples) -> bytes:
    return struct.pack("<12siiffi", b"POINTCACHE2\0", 1, samples.shape[1], 0.0, 1.0, samples.shape[0]) + \
        samples.astype("<f4").tobytes()


#: format -> (suffix, clean bytes, kind): "text" changed anywhere, "header" (its length) in the header only,
#: "crc" anywhere.
FORMATS = {
    "obj": (".obj", _obj(V0, F0), "text"),
    "ply_ascii": (".ply", ply_bytes(V0, F0, "ascii"), "text"),
    "ply_le": (".ply", ply_bytes(V0, F0, "binary_little_endian"), "header"),
    "ply_be": (".ply", ply_bytes(V0, F0, "binary_big_endian"), "header"),
    "off": (".off", off_bytes(V0, F0), "text"),
    "stl_ascii": (".stl", stl_ascii_bytes(V0, F0), "text"),
    "stl_binary": (".stl", stl_binary_bytes(V0, F0), "header"),
    "npz": (".npz", _npz(FRAMES, F0, zipfile.ZIP_STORED), "crc"),
    "npz_deflated": (".npz", _npz(FRAMES, F0, zipfile.ZIP_DEFLATED), "crc"),
    "pc2": (".pc2", _pc2(FRAMES[1:]), "header"),
}


def _header_size(fmt: str, data: bytes) -> int:
    if fmt.startswith("ply"):
        return data.index(b"end_header\n") + 11
    return {"stl_binary": 84, "pc2": 32}.get(fmt, len(data))


def _huge_counts(fmt: str, data: bytes) -> dict:
    """Counts and shapes the file cannot hold, written into its header."""
    n, m = len(V0), len(F0)
    cases = {}
    for big in ("-1", "99999999999999999999", "4294967296", "2147483647"):
        if fmt.startswith("ply"):
            cases[f"vertices_{big}"] = data.replace(f"element vertex {n}\n".encode(), f"element vertex {big}\n".encode())
            cases[f"faces_{big}"] = data.replace(f"element face {m}\n".encode(), f"element face {big}\n".encode())
        elif fmt == "off":
            cases[f"counts_{big}"] = data.replace(f"\n{n} {m} 0\n".encode(), f"\n{n} {big} 0\n".encode())
            cases[f"vertices_{big}"] = data.replace(f"\n{n} {m} 0\n".encode(), f"\n{big} {m} 0\n".encode())
        elif fmt == "obj" and big != "-1":  # -1 is the latest vertex
            cases[f"index_{big}"] = data.replace(b"f 1//1", f"f {big}//1".encode(), 1)
            cases[f"index_-{big}"] = data.replace(b"f 1//1", f"f -{big}//1".encode(), 1)
    if fmt == "stl_binary":
        for count in (0, m + 1, m - 1, 2**32 - 1):
            cases[f"triangles_{count}"] = data[:80] + struct.pack("<I", count) + data[84:]
    if fmt == "pc2":
        for k, field in ((12, "version"), (16, "points"), (28, "samples")):
            for value in (-1, 2**31 - 1, 0):
                cases[f"{field}_{value}"] = data[:k] + struct.pack("<i", value) + data[k + 4:]
    if fmt.startswith("npz"):
        shape = f"({FRAMES.shape[0]}, {FRAMES.shape[1]}, 3)".encode()
        for big in (b"(99999999999, 9, 3)", b"(3, 999999999999, 3)", b"(-3, 9, 3)"):
            cases[f"shape_{big.decode()}"] = _npz_with_header(fmt, shape, big)
    return cases


def _npz_with_header(fmt: str, shape: bytes, new: bytes) -> bytes:
    """The npz with its frames member's header claiming ``new`` (the member rewritten, the zip consistent)."""
    member = io.BytesIO()
    np.save(member, FRAMES)
    raw = member.getvalue()
    raw = raw.replace(shape, new.ljust(len(shape)) if len(new) <= len(shape) else new)
    head_len = struct.unpack("<H", raw[8:10])[0]
    header = raw[10:10 + head_len].rstrip(b" \n")
    header += b" " * (-(10 + len(header) + 1) % 64) + b"\n"
    raw = raw[:8] + struct.pack("<H", len(header)) + header + FRAMES.tobytes()
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED if fmt == "npz_deflated" else zipfile.ZIP_STORED) as zf:
        zf.writestr("frames.npy", raw)
        faces = io.BytesIO()
        np.save(faces, F0)
        zf.writestr("faces.npy", faces.getvalue())
    return out.getvalue()


def _flips(fmt: str, data: bytes, kind: str, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    out = np.frombuffer(data, dtype=np.uint8).copy()
    span = _header_size(fmt, data) if kind == "header" else len(data)
    pos = rng.integers(0, span, int(rng.integers(1, 4)))
    if kind == "crc":
        out[pos] ^= rng.integers(1, 256, pos.size).astype(np.uint8)
    else:
        out[pos] = rng.choice(FOREIGN, pos.size)
    return out.tobytes()


def mutations(fmt: str) -> dict:
    """Every damaged version of ``fmt``'s clean file, by name."""
    _, data, kind = FORMATS[fmt]
    head = _header_size(fmt, data)
    cases = {"bom": BOM + data}
    if kind != "crc":
        region = data if kind == "text" else data[:head]
        rest = b"" if kind == "text" else data[head:]
        if fmt != "stl_binary" and fmt != "pc2":
            cases["crlf"] = region.replace(b"\n", b"\r\n") + rest
            cases["cr_only"] = region.replace(b"\n", b"\r") + rest
        rng = np.random.default_rng(len(fmt))
        for k in range(3):
            at = int(rng.integers(0, len(region)))
            cases[f"nul_{k}"] = data[:at] + b"\0" + data[at:] if kind == "text" else region[:at] + b"\0" + region[at:] + rest
    for cut in CUTS:
        end = cut if isinstance(cut, int) else int(len(data) * cut)
        cases[f"cut_{cut}"] = data[:end]
    cases.update({f"huge_{k}": v for k, v in _huge_counts(fmt, data).items()})
    for seed in range(12):
        cases[f"flip_{seed}"] = _flips(fmt, data, kind, seed)
    return cases


def _read(fmt: str, path: Path, tmp_path: Path):
    """``(positions, faces)`` of the file: the mesh, or every frame of an animation."""
    if fmt.startswith("npz"):
        anim = read_animation(path)
        return anim.frames, anim.faces
    if fmt == "pc2":
        mesh = tmp_path / "rest.obj"
        mesh.write_bytes(_obj(V0, F0))
        anim = read_animation([path, mesh])
        return anim.frames, anim.faces
    return read_mesh(path)


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_every_damaged_file_reads_the_clean_mesh_or_is_one_input_error(tmp_path, fmt):
    suffix, data, _ = FORMATS[fmt]
    clean = tmp_path / f"clean{suffix}"
    clean.write_bytes(data)
    P0, T0 = _read(fmt, clean, tmp_path)
    if fmt.startswith("stl"):  # corners merged into vertices in order of first appearance
        np.testing.assert_allclose(P0[T0], V0[F0], rtol=0, atol=0)
    else:
        np.testing.assert_allclose(P0, FRAMES if fmt in ("npz", "npz_deflated", "pc2") else V0, rtol=0, atol=0)
    outcomes = {"same": [], "refused": []}
    for name, damaged in mutations(fmt).items():
        path = tmp_path / f"{name}{suffix}"
        path.write_bytes(damaged)
        try:
            P, T = _read(fmt, path, tmp_path)
        except InputError as exc:
            message = str(exc)
            assert message.startswith(f"{path}: ") and "\n" not in message, (name, message)
            outcomes["refused"].append(name)
            continue
        np.testing.assert_allclose(P, P0, rtol=0, atol=0, err_msg=name)
        np.testing.assert_array_equal(T, T0, err_msg=name)
        outcomes["same"].append(name)
    assert outcomes["refused"] and len(outcomes["refused"]) + len(outcomes["same"]) == len(mutations(fmt))
    assert "cut_0.5" in outcomes["refused"], outcomes
    assert not [n for n in outcomes["same"] if n.startswith("huge_")], outcomes
    if fmt in ("obj", "ply_ascii", "off", "stl_ascii", "ply_le", "ply_be"):
        assert {"bom", "crlf", "cr_only"} <= set(outcomes["same"]), outcomes


@pytest.mark.parametrize("fmt", ["obj", "ply_le", "off", "stl_binary", "npz"])
def test_damaged_files_at_the_command_line_exit_2_with_one_line(tmp_path, capsys, fmt):
    suffix, _, _ = FORMATS[fmt]
    cases = mutations(fmt)
    for name in ("cut_0.5", "nul_0" if "nul_0" in cases else "flip_0", next(n for n in cases if n.startswith("huge_"))):
        path = tmp_path / f"{name}{suffix}"
        path.write_bytes(cases[name])
        code, out, err = run(capsys, "info", path)
        assert code == 2 and out == "", (name, out, err)
        assert one_error_line(err).startswith(f"nearrigid: error: {path}: "), (name, err)


def test_a_damaged_file_in_a_fresh_process_exits_2_in_time(tmp_path):
    """No hang, no traceback: ``python -m pipeline.cli`` under a timeout."""
    for fmt, name in (("npz", "huge_shape_(99999999999, 9, 3)"), ("ply_le", "huge_vertices_-1")):
        path = tmp_path / f"{fmt}{FORMATS[fmt][0]}"
        path.write_bytes(mutations(fmt)[name])
        proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "info", str(path)], capture_output=True,
                              text=True, timeout=120)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
        assert one_error_line(proc.stderr).startswith(f"nearrigid: error: {path}: ")


# --------------------------------------------------------------------------------------------
# Alembic / USD caches (a child process per read: a few cases)
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def usda(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("usd") / "grid.usda"
    stage = usd_stage(path)
    usd_mesh(stage, "/grid", FRAMES, [3] * len(F0), F0)
    stage.Save()
    return path


def test_usda_text_damage_is_refused_before_the_child(tmp_path, usda):
    data = usda.read_bytes()
    cases = {"bom": (BOM + data, r"starts with a UTF-8 byte-order mark"),
             "cr_only": (data.replace(b"\n", b"\r"), r"line 1: CR-only \(classic Mac\) line ends"),
             "nul": (data.replace(b"faceVertexCounts", b"face\0VertexCounts"), r"line \d+: control byte NUL"),
             "nul_tail": (data + b"\0" * 8, r"line \d+: control byte NUL")}
    for name, (damaged, pattern) in cases.items():
        path = tmp_path / f"{name}.usda"
        path.write_bytes(damaged)
        with pytest.raises(InputError) as info:
            read_animation(path)
        assert str(info.value).startswith(f"{path}: ") and re.search(pattern, str(info.value)), str(info.value)


@pytest.mark.parametrize("case", ["crlf", "cut_0.5", "flip", "index"])
def test_usda_damage_in_the_child_reads_the_same_or_is_one_line(tmp_path, usda, case):
    data = usda.read_bytes()
    damaged = {"crlf": data.replace(b"\n", b"\r\n"), "cut_0.5": data[: len(data) // 2],
               "flip": data.replace(b"faceVertexIndices = [0", b"faceVertexIndices = [@"),
               "index": re.sub(rb"faceVertexIndices = \[\d+", b"faceVertexIndices = [99999999999", data)}[case]
    path = tmp_path / f"{case}.usda"
    path.write_bytes(damaged)
    try:
        anim = read_animation(path)
    except InputError as exc:
        assert str(exc).startswith(f"{path}: ") and "\n" not in str(exc)
        assert case != "crlf"
    else:
        assert case == "crlf"
        np.testing.assert_allclose(anim.frames, FRAMES, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(anim.faces, F0)
