"""Inputs read exactly (issue 24, reproductions 6 and 11): stray bytes never shift an index.

Each case either reads the clean file's mesh exactly or is refused in one line naming the file
(and the line where it helps): a byte-order mark, CR-only or mixed line ends, an uppercase ``V``,
a zero-width space, NUL bytes; PLY / OFF / STL headers that claim more than the file holds; an
``.npz`` whose member header claims a huge shape, random bytes, object arrays.
"""

from __future__ import annotations

import io
import re
import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest

from helpers import off_bytes, one_error_line, ply_bytes, run, stl_ascii_bytes
from nearrigid.testing.synthetic import articulated_animation
from pipeline.errors import InputError
from pipeline.io.readers import read_animation, read_mesh
from pipeline.io.writers import write_obj

BOM = b"\xef\xbb\xbf"


@pytest.fixture(scope="module")
def bar():
    """A small bent bar: three frames with known parts."""
    return articulated_animation("two_bone", n_frames=3, target_faces=300, seed=2)


def _frames_folder(folder: Path, anim, edit=lambda t, data: data) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for t in range(anim.frames.shape[0]):
        path = write_obj(folder / f"bar_{t:02d}.obj", anim.frames[t], anim.faces)
        path.write_bytes(edit(t, path.read_bytes()))
    return folder


def _refused(path, pattern, *, reader=read_mesh):
    with pytest.raises(InputError) as info:
        reader(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ") and "\n" not in message, message
    assert re.search(pattern, message), message
    return message


# --------------------------------------------------------------------------------------------
# OBJ: reproduction 6 and the CR-only line ends of 11
# --------------------------------------------------------------------------------------------

LINE_ENDS = {
    "crlf": lambda d: d.replace(b"\n", b"\r\n"),
    "cr_only": lambda d: d.replace(b"\n", b"\r"),
    "mixed": lambda d: b"\n".join(ln + (b"\r" if i % 3 == 1 else b"") for i, ln in enumerate(d.split(b"\n"))).replace(b"\r\n", b"\r"),
}


@pytest.mark.parametrize("bom", [False, True])
@pytest.mark.parametrize("ends", ["lf"] + sorted(LINE_ENDS))
def test_obj_bom_and_line_ends_read_the_clean_animation(tmp_path, bar, bom, ends):
    """Every frame with the bytes changed (the reference's face-text shortcut included): the same frames."""
    def edit(t, data):
        data = LINE_ENDS[ends](data) if ends != "lf" else data
        return BOM + data if bom else data

    clean = read_animation(_frames_folder(tmp_path / "clean", bar), workers=1)
    for workers in (1, 2):
        got = read_animation(_frames_folder(tmp_path / "edited", bar, edit), workers=workers)
        np.testing.assert_array_equal(got.faces, clean.faces)
        np.testing.assert_allclose(got.frames, clean.frames, rtol=0, atol=0)


def test_obj_bom_gives_the_clean_info(tmp_path, capsys, bar):
    """Reproduction 6: `info` on an OBJ with a BOM says what it says of the clean file."""
    clean = write_obj(tmp_path / "clean.obj", bar.frames[0], bar.faces)
    bom = tmp_path / "bom.obj"
    bom.write_bytes(BOM + clean.read_bytes())
    code_c, out_c, _ = run(capsys, "info", clean)
    code_b, out_b, _ = run(capsys, "info", bom)
    assert code_c == code_b == 0
    assert out_b.replace("bom.obj", "clean.obj") == out_c


HIDDEN_VERTEX = {
    "upper_v": (lambda d: d.replace(b"v ", b"V ", 1), r"line 2: unknown OBJ statement 'V'; keywords are lowercase \('v'\)"),
    "upper_f": (lambda d: d.replace(b"\nf ", b"\nF ", 1), r"line \d+: unknown OBJ statement 'F'; keywords are lowercase"),
    "zero_width_space": (lambda d: d.replace(b"\nv ", "\nv\u200b ".encode(), 1), r"line 2: unknown OBJ statement 'v\\u200b'; it holds non-ASCII"),
    "leading_zwsp": (lambda d: d.replace(b"\nv ", "\n\u200bv ".encode(), 1), r"line 2: unknown OBJ statement '\\u200bv'"),
    "nbsp": (lambda d: d.replace(b"\nv ", "\nv\u00a0".encode(), 1), r"line 2: unknown OBJ statement 'v\\xa0"),
    "bom_mid_file": (lambda d: d.replace(b"\nv ", b"\n" + BOM + b"v ", 1), r"line 2: unknown OBJ statement '\\ufeffv'"),
    "glued": (lambda d: d.replace(b"\nv ", b"\nv", 1), r"line 2: unknown OBJ statement 'v-?\d"),
    "nul_end": (lambda d: d + b"\0" * 16, r"line \d+: control byte NUL in a text file"),
    "nul_line": (lambda d: d.replace(b"\nv ", b"\n\0\nv ", 1), r"line 2: control byte NUL"),
    "nul_in_number": (lambda d: d.replace(b"\nv ", b"\nv \0", 1), r"line 2: control byte NUL"),
    "utf16": (lambda d: b"\xff\xfe" + d.decode().encode("utf-16-le"), r"UTF-16 text"),
}


@pytest.mark.parametrize("name", sorted(HIDDEN_VERTEX))
def test_obj_hidden_or_damaged_vertex_is_refused_in_one_line(tmp_path, capsys, bar, name):
    """Reproduction 6: an uppercase V, a zero-width space, NUL bytes: exit 2 naming the file and line."""
    edit, pattern = HIDDEN_VERTEX[name]
    path = write_obj(tmp_path / f"{name}.obj", bar.frames[0], bar.faces, header="written by the test")
    path.write_bytes(edit(path.read_bytes()))
    _refused(path, pattern)
    code, out, err = run(capsys, "info", path)
    assert code == 2 and out == ""
    assert one_error_line(err).startswith(f"nearrigid: error: {path}: "), err


def test_obj_every_statement_of_the_format_is_still_read(tmp_path, bar):
    clean = write_obj(tmp_path / "clean.obj", bar.frames[0], bar.faces)
    extra = (b"# comment\nmtllib a.mtl\no body\ng g1\ns off\nusemtl skin\nvt 0 0\nvn 0 0 1\nvp 0.5\n"
             b"l 1 2\np 1\ncstype bspline\ndeg 3\nshadow_obj s.obj\ntrace_obj t.obj\n  \t\n")
    path = tmp_path / "statements.obj"
    path.write_bytes(extra + clean.read_bytes())
    V, F = read_mesh(path)
    V0, F0 = read_mesh(clean)
    np.testing.assert_allclose(V, V0, rtol=0, atol=0)
    np.testing.assert_array_equal(F, F0)


# --------------------------------------------------------------------------------------------
# .npz: reproduction 11 (a huge claimed shape, random bytes, object arrays)
# --------------------------------------------------------------------------------------------

def _npy(header: bytes, body: bytes) -> bytes:
    header += b" " * (-(10 + len(header) + 1) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + body


def _npz(path: Path, members: dict, compression=zipfile.ZIP_STORED) -> Path:
    with zipfile.ZipFile(path, "w", compression=compression) as zf:
        for name, data in members.items():
            zf.writestr(name + ".npy", data)
    return path


def _npy_of(array) -> bytes:
    out = io.BytesIO()
    np.save(out, array)
    return out.getvalue()


@pytest.mark.parametrize("compression", [zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED])
def test_npz_header_claiming_a_huge_shape_is_refused_before_allocating(tmp_path, capsys, bar, compression):
    """Reproduction 11: a member whose header claims 1e11 x 4000 x 3 doubles (9.6 PB): exit 2, no allocation."""
    body = _npy(b"{'descr': '<f8', 'fortran_order': False, 'shape': (100000000000, 4000, 3), }", bar.frames.tobytes())
    path = _npz(tmp_path / "huge.npz", {"frames": body, "faces": _npy_of(bar.faces)}, compression)
    _refused(path, r"'frames': its header says shape \(100000000000, 4000, 3\) of float64 = 9600000000000000 "
                   r"bytes, the member holds \d+ \(cut off or damaged\?\)", reader=read_animation)
    code, _, err = run(capsys, "segment", path, "-o", tmp_path / "out")
    assert code == 2 and not (tmp_path / "out").exists()
    assert one_error_line(err).startswith(f"nearrigid: error: {path}: "), err


def test_npz_member_cut_short_and_zip_directory_lies(tmp_path, bar):
    good = _npy_of(bar.frames)
    path = _npz(tmp_path / "short.npz", {"frames": good[:-24], "faces": _npy_of(bar.faces)})
    _refused(path, r"'frames': its header says shape \(3, \d+, 3\) of float64 = \d+ bytes, the member holds \d+",
             reader=read_animation)
    data = bytearray(_npz(tmp_path / "ok.npz", {"frames": good, "faces": _npy_of(bar.faces)}).read_bytes())
    data[len(data) // 3] ^= 0xFF  # a flipped byte inside the stored frames: the zip's CRC says so
    (tmp_path / "flipped.npz").write_bytes(bytes(data))
    _refused(tmp_path / "flipped.npz", r"member frames\.npy fails its CRC-32 check", reader=read_animation)
    deflated = _npz(tmp_path / "deflated.npz", {"frames": good, "faces": _npy_of(bar.faces)}, zipfile.ZIP_DEFLATED)
    cut = deflated.read_bytes()
    (tmp_path / "cut.npz").write_bytes(cut[: len(cut) // 2])
    _refused(tmp_path / "cut.npz", r"a damaged or cut-off zip archive", reader=read_animation)


NOT_AN_NPZ = {
    "random": (lambda anim: np.random.default_rng(5).bytes(700), r"not an \.npz archive \(a zip of \.npy arrays\); it starts with the bytes"),
    "npy": (lambda anim: _npy_of(anim.frames), r"a single \.npy array, not an \.npz archive"),
    "text": (lambda anim: b"frames faces\n", r"not an \.npz archive"),
}


@pytest.mark.parametrize("name", sorted(NOT_AN_NPZ))
def test_npz_that_is_no_archive_never_shows_numpys_pickle_text(tmp_path, capsys, bar, name):
    """Reproduction 11: random bytes gave numpy's allow_pickle text; now one line saying what the file is."""
    make, pattern = NOT_AN_NPZ[name]
    path = tmp_path / f"{name}.npz"
    path.write_bytes(make(bar))
    message = _refused(path, pattern, reader=read_animation)
    assert "pickle" not in message
    code, _, err = run(capsys, "segment", path, "-o", tmp_path / "out")
    assert code == 2 and "pickle" not in err
    one_error_line(err)


def test_npz_object_arrays_are_refused_never_unpickled(tmp_path, bar):
    path = tmp_path / "objects.npz"
    np.savez(path, frames=bar.frames, faces=bar.faces, frame_names=np.array(["a", "b", None], dtype=object))
    _refused(path, r"'frame_names' holds Python objects \(a pickled object array\), which is never loaded",
             reader=read_animation)


@pytest.mark.parametrize("save", [np.savez, np.savez_compressed])
def test_npz_fortran_order_and_compression_read_the_same_frames(tmp_path, bar, save):
    path = tmp_path / "f.npz"
    save(path, frames=np.asfortranarray(bar.frames), faces=bar.faces, frame_names=np.array(["r", "a", "b"]))
    anim = read_animation(path)
    np.testing.assert_allclose(anim.frames, bar.frames, rtol=0, atol=0)
    np.testing.assert_array_equal(anim.faces, bar.faces)
    assert anim.frame_names == ["r", "a", "b"]


# --------------------------------------------------------------------------------------------
# PLY, OFF, STL: the same bytes, and counts that claim what the file does not hold
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
@pytest.mark.parametrize("eol", [b"\n", b"\r\n", b"\r"])
@pytest.mark.parametrize("bom", [b"", BOM])
def test_ply_bom_and_header_line_ends_read_the_same_mesh(tmp_path, bar, fmt, eol, bom):
    V, F = bar.frames[0], bar.faces
    path = tmp_path / "m.ply"
    data = ply_bytes(V, F, fmt, "double")
    head = data.index(b"end_header") + 11
    data = data.replace(b"\n", eol) if fmt == "ascii" else data[:head].replace(b"\n", eol) + data[head:]
    path.write_bytes(bom + data)
    got_V, got_F = read_mesh(path)
    np.testing.assert_allclose(got_V, V, rtol=0, atol=0)
    np.testing.assert_array_equal(got_F, F)


@pytest.mark.parametrize("count", ["-1", "99999999999999999999", "4294967296", "0x10"])
@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_ply_impossible_element_counts_are_one_line(tmp_path, capsys, bar, fmt, count):
    """A negative count read every record of a binary PLY ('buffer size must be a multiple', exit 1)."""
    data = ply_bytes(bar.frames[0], bar.faces, fmt, "double").replace(f"element vertex {len(bar.frames[0])}".encode(),
                                                       f"element vertex {count}".encode())
    path = tmp_path / "counts.ply"
    path.write_bytes(data)
    _refused(path, r"bad PLY header line 'element vertex|declares \d+ (records|lines) but")
    code, _, err = run(capsys, "info", path)
    assert code == 2
    one_error_line(err)


def test_off_bom_cr_only_and_blank_file(tmp_path, bar):
    V, F = bar.frames[0], bar.faces
    text = off_bytes(V, F)
    for name, data in {"bom.off": BOM + text, "cr.off": text.replace(b"\n", b"\r")}.items():
        (tmp_path / name).write_bytes(data)
        got_V, got_F = read_mesh(tmp_path / name)
        np.testing.assert_allclose(got_V, V, rtol=0, atol=0)
        np.testing.assert_array_equal(got_F, F)
    (tmp_path / "blank.off").write_bytes(BOM + b"\n# nothing\n")
    _refused(tmp_path / "blank.off", r"empty file \(blanks and comments only\)")


def test_stl_three_lost_vertex_lines_never_shift_the_corners(tmp_path, bar):
    """Three vertex lines hidden by a zero-width space kept a multiple of 3 and shifted every later corner."""
    clean = stl_ascii_bytes(bar.frames[0], bar.faces)
    lines = clean.split(b"\n")
    for i in (3, 11, 19):  # a corner of each of the first three facets
        assert lines[i].strip().startswith(b"vertex")
        lines[i] = lines[i].replace(b"vertex", "vert\u200bex".encode())
    path = tmp_path / "lost.stl"
    path.write_bytes(b"\n".join(lines))
    _refused(path, r"line 4: 'vert\\u200bex' is not an ASCII STL statement")
    (tmp_path / "clean.stl").write_bytes(clean)
    V0, F0 = read_mesh(tmp_path / "clean.stl")
    for name, data in {"bom.stl": BOM + clean, "cr.stl": clean.replace(b"\n", b"\r"),
                       "crlf.stl": clean.replace(b"\n", b"\r\n")}.items():
        (tmp_path / name).write_bytes(data)
        V, F = read_mesh(tmp_path / name)
        np.testing.assert_allclose(V, V0, rtol=0, atol=0)
        np.testing.assert_array_equal(F, F0)
    (tmp_path / "dropped.stl").write_bytes(clean.replace(b" endloop\n", b"", 1))
    _refused(tmp_path / "dropped.stl", r"line 7: expected 'endloop'")


# --------------------------------------------------------------------------------------------
# transfer: output frame names that collide (reproduction 11)
# --------------------------------------------------------------------------------------------

def test_transfer_frame_names_equal_but_for_case_or_unsafe_characters_get_their_own_files(tmp_path, capsys, bar):
    """'a' and 'A' (or 'a b' and 'a_b') ended as "internal error" (exit 1); now one file each."""
    import json

    from pipeline.transfer_job import output_frame_names

    assert output_frame_names("t.obj", ["a", "A", "a b", "a_b", "a-2"]) == [
        "t_from_a", "t_from_A-3", "t_from_a_b", "t_from_a_b-2", "t_from_a-2"]
    T = 5
    frames = np.concatenate([bar.frames, bar.frames[1:3] * 1.01])[:T]
    src = tmp_path / "src.npz"
    np.savez(src, frames=frames, faces=bar.faces, frame_names=np.array(["rest", "a", "A", "a b", "a_b"]))
    target = write_obj(tmp_path / "target.obj", bar.frames[0] * 1.5, bar.faces)
    out = tmp_path / "out"
    code, _, err = run(capsys, "transfer", src, "--target", target, "-o", out, "--plain", "--format", "obj", "--quiet")
    assert code == 0, err
    files = sorted(p.name for p in (out / "frames").iterdir())
    assert files == sorted(f"target_from_{n}.obj" for n in ("rest", "a", "A-2", "a_b", "a_b-2")), files
    report = json.loads((out / "report.json").read_text())
    assert report["source_frame_names"] == ["rest", "a", "A", "a b", "a_b"]
    back = read_animation(out / "frames", reference=out / "frames" / "target_from_rest.obj")
    assert back.frames.shape == (T, len(bar.frames[0]), 3)
