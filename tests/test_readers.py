"""pipeline.io.readers: formats, vertex/face order, frame ordering, and one clear error per bad file."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from helpers import SHARED_DATA
import nearrigid
from pipeline.animation import Animation
from pipeline.errors import InputError
from pipeline.io.readers import natural_sorted, order_frames, read_animation, read_mesh, read_pc2
from pipeline.io.writers import write_animation, write_ply

DATA = SHARED_DATA
GALLOP = DATA / "horse-gallop"
LION = DATA / "lion-poses"


def slow_obj(path):
    """The plainest possible OBJ parse, line by line, for comparison."""
    V, F = [], []
    with open(path) as f:
        for line in f:
            words = line.split()
            if words and words[0] == "v":
                V.append([float(w) for w in words[1:4]])
            elif words and words[0] == "f":
                F.append([int(w.split("/")[0]) - 1 for w in words[1:]])
    return np.array(V), np.array(F)


# A tetrahedron: 4 vertices, 4 faces, used by most synthetic cases.
TET_V = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
TET_F = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])


def obj_text(V, F):
    V, F = np.asarray(V).tolist(), np.asarray(F).tolist()
    return "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in V) + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in F)


def write(path: Path, text) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


def tet_folder(folder: Path, names, scale=None) -> Path:
    for i, name in enumerate(names):
        write(folder / name, obj_text(TET_V * (1.0 + i if scale is None else scale[i]), TET_F))
    return folder


# --------------------------------------------------------------------------------------------
# OBJ parsing
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("path", [GALLOP / "horse-gallop.obj", GALLOP / "0001.obj", GALLOP / "0037.obj",
                                  LION / "lion-reference.obj"], ids=lambda p: p.name)
def test_obj_matches_line_by_line_parse(path):
    V, F = read_mesh(path)
    V_slow, F_slow = slow_obj(path)
    assert V.dtype == np.float64 and F.dtype == np.int64
    assert V.shape == V_slow.shape and F.shape == F_slow.shape
    np.testing.assert_allclose(V, V_slow, rtol=0, atol=0)  # both parsers round correctly
    np.testing.assert_array_equal(F, F_slow)


def test_obj_all_corner_forms_comments_crlf_and_relative_indices(tmp_path):
    text = (
        "# header comment\r\n"
        "mtllib x.mtl\r\n"
        "o thing\r\n"
        "v 0 0 0\r\n"
        "v 1.5e0 0 0 1.0\r\n"          # optional w
        "  v 0 1 0 0.1 0.2 0.3\r\n"   # indented, with vertex colours
        "vt 0.5 0.5\r\n"
        "vn 0 0 1\r\n"
        "g part\r\n"
        "f 1/1/1 2/1/1 3/1/1 # trailing comment\r\n"
        "v -1 -2 -3\r\n"
        "f 1//1 -3//1 -1//1\r\n"      # -1 is vertex 4, -3 is vertex 2 (as seen from this line)
        "\tf 2/1 3/1 4/1\r\n"
        "s off\r\n"
        "f -4 -2 -1"                   # no final newline
    )
    V, F = read_mesh(write(tmp_path / "forms.obj", text))
    np.testing.assert_allclose(V, [[0, 0, 0], [1.5, 0, 0], [0, 1, 0], [-1, -2, -3]], rtol=0, atol=0)
    np.testing.assert_array_equal(F, [[0, 1, 2], [0, 1, 3], [1, 2, 3], [0, 2, 3]])


def test_obj_faces_interleaved_with_vertices(tmp_path):
    # Vertices defined between faces, with relative indices pointing at the latest ones.
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 5 5 5\nv 6 5 5\nv 5 6 5\nf -3 -2 -1\nf 1 2 4\n"
    V, F = read_mesh(write(tmp_path / "inter.obj", text))
    assert V.shape == (6, 3)
    np.testing.assert_array_equal(F, [[0, 1, 2], [3, 4, 5], [0, 1, 3]])


def test_obj_many_lines_separated_by_other_statements(tmp_path):
    # More than 256 runs of consecutive v lines exercises the masked gather path.
    rng = np.random.default_rng(3)
    V = rng.normal(size=(600, 3))
    F = rng.integers(0, 600, size=(400, 3))
    lines = []
    for i, v in enumerate(V.tolist()):
        lines.append(f"v {v[0]!r} {v[1]!r} {v[2]!r}")
        lines.append(f"vt {i} 0")
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}\nvn 0 0 1" for a, b, c in F.tolist()]
    V2, F2 = read_mesh(write(tmp_path / "runs.obj", "\n".join(lines)))
    np.testing.assert_allclose(V2, V, rtol=0, atol=0)
    np.testing.assert_array_equal(F2, F)


# --------------------------------------------------------------------------------------------
# PLY, OFF, STL
# --------------------------------------------------------------------------------------------

def test_ply_binary_round_trip_keeps_order(tmp_path):
    rng = np.random.default_rng(0)
    V = rng.normal(size=(50, 3))
    F = rng.integers(0, 50, size=(80, 3))
    V2, F2 = read_mesh(write_ply(tmp_path / "m.ply", V, F, double=True))
    np.testing.assert_allclose(V2, V, rtol=0, atol=0)
    np.testing.assert_array_equal(F2, F)


def test_ply_ascii_and_big_endian(tmp_path):
    header = ("ply\nformat ascii 1.0\ncomment hi\nelement vertex 4\nproperty float nx\nproperty float x\n"
              "property float y\nproperty float z\nelement face 4\nproperty uchar flags\n"
              "property list uchar int vertex_indices\nproperty uchar red\nend_header\n")
    body = "".join(f"9 {x} {y} {z}\n" for x, y, z in TET_V) + "".join(f"7 3 {a} {b} {c} 200\n" for a, b, c in TET_F)
    V, F = read_mesh(write(tmp_path / "a.ply", header + body))
    np.testing.assert_allclose(V, TET_V, rtol=0, atol=0)
    np.testing.assert_array_equal(F, TET_F)

    big = ("ply\nformat binary_big_endian 1.0\nelement vertex 4\nproperty double x\nproperty double y\n"
           "property double z\nelement face 4\nproperty list uchar uint vertex_indices\nend_header\n").encode()
    big += TET_V.astype(">f8").tobytes()
    rec = np.zeros(4, dtype=[("n", "u1"), ("i", ">u4", (3,))])
    rec["n"], rec["i"] = 3, TET_F
    V, F = read_mesh(write(tmp_path / "b.ply", big + rec.tobytes()))
    np.testing.assert_allclose(V, TET_V, rtol=0, atol=0)
    np.testing.assert_array_equal(F, TET_F)


def test_off(tmp_path):
    text = ("OFF\n# a comment\n4 4 6\n" + "".join(f"{x} {y} {z}\n" for x, y, z in TET_V) + "\n"
            + "".join(f"3 {a} {b} {c} 255 0 0\n" for a, b, c in TET_F))
    V, F = read_mesh(write(tmp_path / "t.off", text))
    np.testing.assert_allclose(V, TET_V, rtol=0, atol=0)
    np.testing.assert_array_equal(F, TET_F)
    V, F = read_mesh(write(tmp_path / "t2.off", "OFF 4 4 0\n" + text.split("6\n", 1)[1]))
    np.testing.assert_array_equal(F, TET_F)


def stl_bytes(V, F) -> bytes:
    rec = np.zeros(len(F), dtype=[("n", "<f4", (3,)), ("c", "<f4", (3, 3)), ("a", "<u2")])
    rec["c"] = V[F]
    return b"\0" * 80 + struct.pack("<I", len(F)) + rec.tobytes()


def stl_ascii(V, F) -> str:
    out = ["solid t"]
    for tri in V[F].tolist():
        out += ["  facet normal 0 0 0", "    outer loop"] + [f"      vertex {x!r} {y!r} {z!r}" for x, y, z in tri]
        out += ["    endloop", "  endfacet"]
    return "\n".join(out + ["endsolid t"]) + "\n"


def test_stl_merges_equal_corners_in_first_appearance_order(tmp_path):
    for name, data in (("b.stl", stl_bytes(TET_V, TET_F)), ("a.stl", stl_ascii(TET_V, TET_F))):
        V, F = read_mesh(write(tmp_path / name, data))
        assert V.shape == (4, 3)
        # First appearance: facet 0 gives vertices 0, 2, 1 of the tetrahedron, then facet 1 adds 3.
        np.testing.assert_allclose(V, TET_V[[0, 2, 1, 3]], rtol=0, atol=0)
        np.testing.assert_allclose(V[F], TET_V[TET_F], rtol=0, atol=0)
        np.testing.assert_array_equal(F[0], [0, 1, 2])


def test_stl_frames_reuse_the_reference_merge(tmp_path):
    folder = tmp_path / "stl"
    write(folder / "rest.stl", stl_bytes(TET_V, TET_F))
    moved = TET_V.copy()
    moved[3] = moved[1]  # two vertices coincide in this pose: a fresh merge would give 3
    write(folder / "pose1.stl", stl_bytes(moved, TET_F))
    anim = read_animation(folder)
    assert anim.frame_names == ["rest", "pose1"]
    assert anim.frames.shape == (2, 4, 3)
    np.testing.assert_allclose(anim.frames[1][anim.faces], moved[TET_F], rtol=0, atol=0)
    broken = TET_V[TET_F].copy()
    broken[2, 0] += 1.0  # corner of vertex 1 in facet 2 moves apart from its other copies
    rec = np.zeros(4, dtype=[("n", "<f4", (3,)), ("c", "<f4", (3, 3)), ("a", "<u2")])
    rec["c"] = broken
    write(folder / "pose2.stl", b"\0" * 80 + struct.pack("<I", 4) + rec.tobytes())
    with pytest.raises(InputError, match=r"pose2\.stl.*facet 2.*not the same connectivity"):
        read_animation(folder)


# --------------------------------------------------------------------------------------------
# Frame order and reference
# --------------------------------------------------------------------------------------------

def test_natural_sort():
    names = ["10.obj", "2.obj", "1.obj", "a10b2.obj", "a2b10.obj", "a2b2.obj", "B1.obj"]
    assert [p.name for p in natural_sorted(names)] == ["1.obj", "2.obj", "10.obj", "a2b2.obj", "a2b10.obj",
                                                       "a10b2.obj", "B1.obj"]


def test_reference_rules():
    assert order_frames(["f10.obj", "f2.obj", "my-reference.obj", "f1.obj"])[0].name == "my-reference.obj"
    # One stem without digits: horse-gallop among 0001.. (but lion-01 style stems all have digits).
    assert [p.name for p in order_frames(["0002.obj", "horse-gallop.obj", "0001.obj"])] == [
        "horse-gallop.obj", "0001.obj", "0002.obj"]
    assert order_frames(["lion-02.obj", "lion-10.obj", "lion-01.obj"])[0].name == "lion-01.obj"
    assert order_frames(["b.obj", "a.obj", "c1.obj"])[0].name == "a.obj"  # two without digits: first
    assert [p.name for p in order_frames(["1.obj", "2.obj", "3.obj"], reference="2.obj")] == ["2.obj", "1.obj", "3.obj"]
    with pytest.raises(InputError, match="several files look like the reference"):
        order_frames(["a-reference.obj", "b-reference.obj", "1.obj"])


def test_horse_gallop_folder():
    anim = read_animation(GALLOP)
    assert isinstance(anim, Animation)
    assert (anim.n_frames, anim.n_vertices, anim.n_faces) == (49, 8431, 16843)
    assert anim.frame_names == ["horse-gallop"] + [f"{i:04d}" for i in range(1, 49)]
    assert anim.frames.flags.c_contiguous and anim.frames.dtype == np.float64
    for t in (0, 1, 48):
        V, F = slow_obj(GALLOP / f"{anim.frame_names[t]}.obj")
        np.testing.assert_allclose(anim.frames[t], V, rtol=0, atol=0)
        np.testing.assert_array_equal(anim.faces, F)
    # The data's README: frames t and t + 24 are identical for t = 4, 12, 13, 18, 24.
    for t in (4, 12, 13, 18, 24):
        np.testing.assert_allclose(anim.frames[t], anim.frames[t + 24], rtol=0, atol=0)
    assert not np.allclose(anim.frames[1], anim.frames[2], rtol=0, atol=1e-6)


def test_lion_poses_folder_and_reference_override():
    anim = read_animation(LION)
    assert anim.n_frames == 10 and anim.frame_names[0] == "lion-reference"
    assert anim.frame_names[1:] == [f"lion-{i:02d}" for i in range(1, 10)]
    other = read_animation(LION, reference="lion-05.obj")  # a bare name is looked up in the folder
    assert other.frame_names[:3] == ["lion-05", "lion-01", "lion-02"]
    assert "lion-reference" in other.frame_names and other.n_frames == 10
    np.testing.assert_allclose(other.frames[0], anim.frames[anim.frame_names.index("lion-05")], rtol=0, atol=0)


def test_glob_and_list_inputs_and_progress(tmp_path):
    folder = tet_folder(tmp_path / "seq", ["frame10.obj", "frame2.obj", "rest.obj", "frame1.obj"])
    write(folder / "notes.txt", "not a mesh")
    calls = []
    anim = read_animation(folder, progress=lambda i, n: calls.append((i, n)))
    assert anim.frame_names == ["rest", "frame1", "frame2", "frame10"]
    assert calls == [(1, 4), (2, 4), (3, 4), (4, 4)]
    np.testing.assert_allclose(anim.frames[0], TET_V * 3.0, rtol=0, atol=0)  # rest.obj was written third
    by_glob = read_animation(str(folder / "*.obj"))
    by_list = read_animation([folder / "frame2.obj", folder / "rest.obj", folder / "frame10.obj", folder / "frame1.obj"])
    for other in (by_glob, by_list):
        assert other.frame_names == anim.frame_names
        np.testing.assert_allclose(other.frames, anim.frames, rtol=0, atol=0)
    threaded_calls = []
    threaded = read_animation(folder, workers=3, progress=lambda i, n: threaded_calls.append((i, n)))
    assert threaded.frame_names == anim.frame_names and threaded_calls == calls
    np.testing.assert_allclose(threaded.frames, anim.frames, rtol=0, atol=0)


def test_single_mesh_is_a_one_frame_animation(tmp_path):
    anim = read_animation(write(tmp_path / "one.obj", obj_text(TET_V, TET_F)))
    assert anim.n_frames == 1 and anim.frame_names == ["one"]


# --------------------------------------------------------------------------------------------
# npz and pc2
# --------------------------------------------------------------------------------------------

def test_npz_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    frames = rng.normal(size=(3, 4, 3))
    [path] = write_animation(tmp_path / "out", frames, TET_F, ["a", "b", "c"], fmt="npz")
    anim = read_animation(path)
    np.testing.assert_allclose(anim.frames, frames, rtol=0, atol=0)
    np.testing.assert_array_equal(anim.faces, TET_F)
    assert anim.frame_names == ["a", "b", "c"]
    np.savez(tmp_path / "plain.npz", frames=frames.astype(np.float32), faces=TET_F.astype(np.int32))
    plain = read_animation(tmp_path / "plain.npz")
    assert plain.frames.dtype == np.float64 and plain.faces.dtype == np.int64
    assert plain.frame_names == ["plain_0000", "plain_0001", "plain_0002"]


def pc2_bytes(samples: np.ndarray, start=0.0, rate=1.0) -> bytes:
    S, P, _ = samples.shape
    return struct.pack("<12siiffi", b"POINTCACHE2\0", 1, P, start, rate, S) + samples.astype("<f4").tobytes()


def test_pc2_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    samples = rng.normal(size=(5, 4, 3))
    pc2 = write(tmp_path / "anim.pc2", pc2_bytes(samples))
    mesh = write(tmp_path / "rest.obj", obj_text(TET_V, TET_F))
    np.testing.assert_allclose(read_pc2(pc2), samples.astype(np.float32), rtol=0, atol=0)
    for anim in (read_animation([pc2, mesh]), read_animation(pc2, reference=mesh)):
        assert anim.n_frames == 6
        np.testing.assert_allclose(anim.frames[0], TET_V, rtol=0, atol=0)
        np.testing.assert_allclose(anim.frames[1:], samples.astype(np.float32), rtol=0, atol=0)
        np.testing.assert_array_equal(anim.faces, TET_F)
        assert anim.frame_names == ["rest"] + [f"anim_{s:04d}" for s in range(5)]


# --------------------------------------------------------------------------------------------
# Bad input: one InputError naming the file and the problem
# --------------------------------------------------------------------------------------------

GOOD = obj_text(TET_V, TET_F)

BAD_OBJ = {
    "empty.obj": ("", "empty file"),
    "blank.obj": ("\n  \n", "empty file"),
    "no_faces.obj": ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces"),
    "no_vertices.obj": ("f 1 2 3\n", "no vertices"),
    "index_out_of_range.obj": (GOOD + "f 1 2 9\n", r"line 9: a face references vertex 9 but the file has 4 vertices"),
    "relative_out_of_range.obj": ("v 0 0 0\nv 1 0 0\nf -1 -2 -3\nv 0 1 0\n", "line 3: a face references vertex"),
    "cut_mid_number.obj": (GOOD + "v 0.5 1e", r"line 9: expected a number in a vertex line, got '1e'"),
    "cut_vertex.obj": (GOOD.replace("v 0.0 0.0 1.0\n", "v 0.0 0.0\n"), "line 4: vertex with 2 coordinates"),
    "cut_face.obj": (GOOD[:-3], "line 8: face with 2 vertices"),
    "not_a_number.obj": (GOOD.replace("v 1.0 0.0 0.0", "v 1.0 abc 0.0"), "line 2: .*'abc'"),
    "bad_index.obj": (GOOD.replace("f 1 2 4", "f 1 2 4.5"), "line 6: expected an integer in a face line, got '4.5'"),
    "nan.obj": (GOOD.replace("v 1.0 0.0 0.0", "v 1.0 nan 0.0"), "line 2: vertex 1 has a NaN or infinite"),
    "inf.obj": (GOOD.replace("v 0.0 1.0 0.0", "v 0.0 inf 0.0"), "line 3: vertex 2 has a NaN or infinite"),
    "quad.obj": (GOOD + "f 1 2 3 4\n", "line 9: face with 4 vertices; only triangles"),
    "polygon_slash.obj": (GOOD + "f 1/1 2/1 3/1 4/1 1/1\n", "line 9: face with 5 vertices"),
    "zero_index.obj": (GOOD.replace("f 1 3 2", "f 0 3 2"), "line 5: vertex index 0"),
    "binary.obj": (b"\x00\x01\x02v 1 2\x00 3\n", None),
}


@pytest.mark.parametrize("name", sorted(BAD_OBJ))
def test_bad_obj_files(tmp_path, name):
    text, problem = BAD_OBJ[name]
    path = write(tmp_path / name, text)
    with pytest.raises(InputError) as info:
        read_mesh(path)
    message = str(info.value)
    assert message.startswith(f"{path}: "), message
    assert "\n" not in message
    if problem is not None:
        assert __import__("re").search(problem, message), message
    assert isinstance(info.value, nearrigid.InputError) and isinstance(info.value, ValueError)
    with pytest.raises(InputError, match=name.replace(".", r"\.")):  # through read_animation too
        read_animation(path)


def ply_header(nv, nf, fmt="binary_little_endian"):
    return (f"ply\nformat {fmt} 1.0\nelement vertex {nv}\nproperty float x\nproperty float y\nproperty float z\n"
            f"element face {nf}\nproperty list uchar int vertex_indices\nend_header\n").encode()


def ply_body(V, F, sizes=None):
    rec = np.zeros(len(F), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"] = 3 if sizes is None else sizes
    rec["i"] = F
    return V.astype("<f4").tobytes() + rec.tobytes()


BAD_OTHER = {
    "truncated.ply": (ply_header(4, 4) + ply_body(TET_V, TET_F)[:-7], "declares 4 records but the file holds only 3"),
    "quad.ply": (ply_header(4, 4) + ply_body(TET_V, TET_F, sizes=[3, 4, 3, 3]), "face 1 has 4 vertices"),
    "range.ply": (ply_header(4, 4) + ply_body(TET_V, TET_F + 1), "references vertex 4 but the file has 4 vertices"),
    "nan.ply": (ply_header(4, 4) + ply_body(np.where(TET_V == 1, np.nan, TET_V), TET_F), "NaN"),
    "noheader.ply": (b"ply\nformat ascii 1.0\nelement vertex 1\n", "no 'end_header'"),
    "ascii_quad.ply": (ply_header(4, 2, "ascii") + b"0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n4 0 1 2 3\n",
                       "line 15: face 1 has 4 vertices"),
    "ascii_short.ply": (ply_header(4, 2, "ascii") + b"0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n", "declares 2 lines"),
    "quad.off": (b"OFF\n4 1 0\n0 0 0\n1 0 0\n0 1 0\n1 1 0\n4 0 1 2 3\n", "line 7: face 0 has 4 vertices"),
    "truncated.off": (b"OFF\n4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n", "only 5 data lines follow"),
    "range.off": (b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n", "references vertex 3 but the file has 3"),
    "header.off": (b"PLY\n3 1 0\n", "expected an 'OFF' header"),
    "truncated.stl": (stl_bytes(TET_V, TET_F)[:-10], "neither an ASCII STL"),
    "cut.stl": (stl_ascii(TET_V, TET_F)[:-60].encode(), "ends inside a facet, before its 'vertex' line"),
    "mesh.xyz": (b"1 2 3\n", "unknown extension '.xyz'"),
}


@pytest.mark.parametrize("name", sorted(BAD_OTHER))
def test_bad_ply_off_stl_files(tmp_path, name):
    data, problem = BAD_OTHER[name]
    path = write(tmp_path / name, data)
    with pytest.raises(InputError) as info:
        read_animation(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ") and "\n" not in message, message
    assert __import__("re").search(problem, message), message


def test_missing_and_empty_inputs(tmp_path):
    with pytest.raises(InputError, match=r"nothing-here: no such file or folder"):
        read_animation(tmp_path / "nothing-here")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=r"empty: no mesh files .* \(it is empty\)"):
        read_animation(tmp_path / "empty")
    write(tmp_path / "docs" / "README.txt", "hello")
    with pytest.raises(InputError, match=r"docs: no mesh files .* \(1 other files\)"):
        read_animation(tmp_path / "docs")
    with pytest.raises(InputError, match=r"no mesh files match this pattern"):
        read_animation(str(tmp_path / "docs" / "*.obj"))
    write(tmp_path / "docs" / "a.obj", GOOD)
    with pytest.raises(InputError, match=r"missing\.obj: reference mesh not found"):
        read_animation(tmp_path / "docs", reference=tmp_path / "missing.obj")
    with pytest.raises(InputError, match="no input files given"):
        read_animation([])


def test_frame_vertex_count_differs(tmp_path):
    folder = tet_folder(tmp_path / "seq", ["rest.obj", "f1.obj"])
    write(folder / "f2.obj", obj_text(np.vstack([TET_V, [[2.0, 2.0, 2.0]]]), TET_F))
    with pytest.raises(InputError, match=r"f2\.obj: 5 vertices, but the reference rest\.obj has 4"):
        read_animation(folder)


@pytest.mark.parametrize("workers", [1, 3])
def test_frame_faces_differ_reports_first_bad_frame(tmp_path, workers):
    folder = tet_folder(tmp_path / "seq", ["rest.obj"] + [f"f{i}.obj" for i in range(1, 8)])
    changed = TET_F.copy()
    changed[2] = [3, 2, 1]
    write(folder / "f3.obj", obj_text(TET_V, changed))
    write(folder / "f6.obj", obj_text(TET_V, TET_F[:3]))
    with pytest.raises(InputError, match=r"f3\.obj: face 2 is \(3, 2, 1\) here but \(1, 2, 3\) in the reference rest\.obj"):
        read_animation(folder, workers=workers)
    write(folder / "f3.obj", obj_text(TET_V, TET_F))
    with pytest.raises(InputError, match=r"f6\.obj: 3 faces, but the reference rest\.obj has 4"):
        read_animation(folder, workers=workers)


def test_bad_npz(tmp_path):
    np.savez(tmp_path / "keys.npz", positions=np.zeros((2, 4, 3)), faces=TET_F)
    with pytest.raises(InputError, match=r"keys\.npz: npz needs arrays 'frames'.*missing frames \(has: faces, positions\)"):
        read_animation(tmp_path / "keys.npz")
    np.savez(tmp_path / "shape.npz", frames=np.zeros((2, 4, 2)), faces=TET_F)
    with pytest.raises(InputError, match=r"shape\.npz: 'frames': expected shape \(T, n, 3\), got \(2, 4, 2\)"):
        read_animation(tmp_path / "shape.npz")
    np.savez(tmp_path / "faces.npz", frames=np.zeros((2, 4, 3)), faces=TET_F + 1)
    with pytest.raises(InputError, match=r"faces\.npz: 'faces': expected vertex indices in \[0, 3\], got range \[1, 4\]"):
        read_animation(tmp_path / "faces.npz")
    np.savez(tmp_path / "names.npz", frames=np.zeros((2, 4, 3)), faces=TET_F, frame_names=np.array(["a"]))
    with pytest.raises(InputError, match=r"names\.npz: 'frame_names' has 1 entries, expected 2"):
        read_animation(tmp_path / "names.npz")
    write(tmp_path / "junk.npz", b"this is not a zip file")
    with pytest.raises(InputError, match=r"junk\.npz: not an \.npz archive"):
        read_animation(tmp_path / "junk.npz")
    np.savez(tmp_path / "ok.npz", frames=np.zeros((2, 4, 3)), faces=TET_F)
    with pytest.raises(InputError, match=r"ok\.npz: an \.npz holds a whole animation"):
        read_animation([tmp_path / "ok.npz", tmp_path / "ok.npz", write(tmp_path / "m.obj", GOOD)])


def test_bad_pc2(tmp_path):
    mesh = write(tmp_path / "rest.obj", GOOD)
    samples = np.zeros((3, 4, 3))
    write(tmp_path / "short.pc2", pc2_bytes(samples)[:-4])
    with pytest.raises(InputError, match=r"short\.pc2: header says 3 samples x 4 points = 176 bytes, the file has 172"):
        read_animation([tmp_path / "short.pc2", mesh])
    write(tmp_path / "points.pc2", pc2_bytes(np.zeros((3, 5, 3))))
    with pytest.raises(InputError, match=r"points\.pc2: 5 points per sample, but the mesh rest\.obj has 4 vertices"):
        read_animation([tmp_path / "points.pc2", mesh])
    write(tmp_path / "magic.pc2", b"POINTCACHE3\0" + pc2_bytes(samples)[12:])
    with pytest.raises(InputError, match=r"magic\.pc2: expected the signature"):
        read_animation([tmp_path / "magic.pc2", mesh])
    write(tmp_path / "tiny.pc2", b"POINT")
    with pytest.raises(InputError, match=r"tiny\.pc2: 5 bytes, shorter than the 32-byte"):
        read_animation([tmp_path / "tiny.pc2", mesh])
    write(tmp_path / "ok.pc2", pc2_bytes(samples))
    with pytest.raises(InputError, match=r"ok\.pc2: a \.pc2 point cache needs exactly one mesh"):
        read_animation(tmp_path / "ok.pc2")


def test_input_error_pickles():
    import pickle

    err = pickle.loads(pickle.dumps(InputError("/a/b.obj", "line 3:\n bad")))
    assert str(err) == "/a/b.obj: line 3: bad" and err.path == "/a/b.obj"


def test_stderr_progress_draws_only_the_final_line_off_a_terminal():
    import io

    from pipeline.io.readers import stderr_progress

    class Tty(io.StringIO):
        def isatty(self):
            return True

    plain, tty = io.StringIO(), Tty()
    bars = [stderr_progress("frames", stream=plain, width=4), stderr_progress("frames", stream=tty, width=4, min_interval=0)]
    for bar in bars:
        for i in range(1, 5):
            bar(i, 4)
    assert plain.getvalue() == "\rframes [####] 4/4\n"
    assert tty.getvalue() == "\rframes [#...] 1/4\rframes [##..] 2/4\rframes [###.] 3/4\rframes [####] 4/4\n"
