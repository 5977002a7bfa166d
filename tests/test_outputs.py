"""pipeline.io.outputs / report / progress: the result folder, its atomic swap, and reading it back."""

from __future__ import annotations

import io
import json
import logging
from pathlib import Path

import numpy as np
import pytest

import nearrigid
from pipeline.animation import Animation
from pipeline.errors import InputError
from pipeline.io.outdir import MARKER
from pipeline.io.outputs import REQUIRED_FILES, OutputDirError, check_outdir, load_results, write_results
from pipeline.colors import part_colors
from pipeline.progress import stage_progress
from pipeline.io.readers import read_mesh
from pipeline.report import build_report, summary_text
from pipeline.run import PipelineParams, segment_animation


@pytest.fixture(scope="module")
def segmented():
    """A quadruped (1956 faces, 8 frames) segmented coarse-to-fine at 1000 faces."""
    from nearrigid.testing.synthetic import articulated_animation

    s = articulated_animation("quadruped", n_frames=8)
    anim = Animation(s.frames, s.faces, source="quadruped")
    params = PipelineParams(target_faces=1000)
    result = segment_animation(anim, params)
    assert result.coarse is not None  # the coarse files are part of what is tested
    return anim, result, params


@pytest.fixture(scope="module")
def written(segmented, tmp_path_factory):
    anim, result, params = segmented
    out = tmp_path_factory.mktemp("written") / "out"
    write_results(out, anim, result, params, part_meshes=True, extra_report={"timings": {"read": 0.25}, "note": "x"})
    return out


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".tmp-" in p.name or ".old-" in p.name)


def read_ply_colors(path: Path):
    """Vertex and face colour columns of a binary PLY as written by pipeline.io.writers.write_ply."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().splitlines()
    assert "format binary_little_endian 1.0" in header
    n = int(next(h for h in header if h.startswith("element vertex")).split()[-1])
    m = int(next(h for h in header if h.startswith("element face")).split()[-1])
    vprops = [h.split()[-1] for h in header[header.index(f"element vertex {n}") + 1:header.index(f"element face {m}")]]
    assert vprops == ["x", "y", "z", "red", "green", "blue"]
    vdt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    fdt = np.dtype([("n", "u1"), ("idx", "<i4", (3,)), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    v = np.frombuffer(data, dtype=vdt, count=n, offset=end)
    f = np.frombuffer(data, dtype=fdt, count=m, offset=end + n * vdt.itemsize)
    assert end + n * vdt.itemsize + m * fdt.itemsize == len(data)
    rgb = lambda r: np.stack([r["red"], r["green"], r["blue"]], axis=1)  # noqa: E731
    return rgb(v), rgb(f), f["idx"]


# ------------------------------------------------------------------------------ contents


def test_all_files_and_round_trip(segmented, written):
    anim, result, params = segmented
    names = {p.name for p in written.iterdir()}
    assert set(REQUIRED_FILES) | {"coarse.npz", "parts", MARKER} == names
    assert leftovers(written.parent) == []

    r = load_results(written)
    m, n = anim.n_faces, anim.n_vertices
    np.testing.assert_array_equal(r.labels, result.labels)
    assert r.labels.dtype == np.int64 and r.labels.shape == (m,)
    txt = np.array((written / "labels.txt").read_text().split(), dtype=np.int64)
    np.testing.assert_array_equal(txt, result.labels)
    # Same vertex and face order as the input; coordinates stored as float32.
    np.testing.assert_array_equal(r.faces, anim.faces)
    np.testing.assert_allclose(r.reference, anim.frames[0], rtol=0, atol=1e-6 * np.abs(anim.frames[0]).max())
    np.testing.assert_array_equal(r.R, result.R)
    np.testing.assert_array_equal(r.t, result.t)
    np.testing.assert_array_equal(r.vertex_part, nearrigid.vertex_labels(anim.frames[0], anim.faces, result.labels))
    assert r.frame_names == anim.frame_names
    np.testing.assert_array_equal(r.pairs, result.pairs)
    np.testing.assert_array_equal(r.D, result.D)
    np.testing.assert_array_equal(r.face_deformation, result.face_deformation)
    assert r.D_computed is True
    assert len(r.feature_faces) == result.n_parts
    for a, b in zip(r.feature_faces, result.feature_faces):
        np.testing.assert_array_equal(a, b)

    c = r.coarse
    assert c is not None
    np.testing.assert_array_equal(c.frames, result.coarse.frames)
    np.testing.assert_array_equal(c.faces, result.coarse.faces)
    np.testing.assert_array_equal(c.labels, result.coarse_labels)
    np.testing.assert_array_equal(c.coarse_of_face, result.coarse_of_face)
    np.testing.assert_array_equal(c.D, result.segmentation.D)
    assert sum(len(f) for f in c.feature_faces) == sum(len(f) for f in result.segmentation.feature_faces)
    # Colours in the report are the palette's (to 8 bits).
    expect = part_colors(result.labels, result.pairs)
    np.testing.assert_allclose(r.part_colors, expect, rtol=0, atol=0.5 / 255 + 1e-12)


def test_ply_colours_are_the_parts_and_open3d_sees_them(segmented, written):
    import open3d as o3d

    anim, result, _ = segmented
    colors = np.round(part_colors(result.labels, result.pairs) * 255).astype(np.uint8)
    vcol, fcol, fidx = read_ply_colors(written / "segments.ply")
    np.testing.assert_array_equal(fidx, anim.faces)
    np.testing.assert_array_equal(fcol, colors[result.labels])
    vp = nearrigid.vertex_labels(anim.frames[0], anim.faces, result.labels)
    np.testing.assert_array_equal(vcol[vp >= 0], colors[vp[vp >= 0]])

    mesh = o3d.io.read_triangle_mesh(str(written / "segments.ply"))
    assert mesh.has_vertex_colors()
    np.testing.assert_array_equal(np.asarray(mesh.triangles), anim.faces)
    np.testing.assert_allclose(np.asarray(mesh.vertices), anim.frames[0], rtol=0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(mesh.vertex_colors)[vp >= 0], colors[vp[vp >= 0]] / 255.0, atol=1e-6)


def test_rigid_motions_reproduce_the_reported_rigidity_error(segmented, written):
    anim, result, _ = segmented
    z = np.load(written / "rigid.npz")
    R, t, vp = z["R"], z["t"], z["vertex_part"]
    K, T = result.n_parts, anim.n_frames
    assert R.shape == (K, T, 3, 3) and t.shape == (K, T, 3) and vp.shape == (anim.n_vertices,)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    # Frame 0 is the reference: every part's motion is the identity there.
    np.testing.assert_allclose(R[:, 0], np.broadcast_to(np.eye(3), (K, 3, 3)), atol=1e-9)
    np.testing.assert_allclose(t[:, 0], 0.0, atol=1e-9)
    X = anim.frames
    use = vp >= 0
    pred = np.einsum("tvab,vb->tva", R[vp[use]].transpose(1, 0, 2, 3), X[0, use]) + t[vp[use]].transpose(1, 0, 2)
    rms = np.sqrt(((X[:, use] - pred) ** 2).sum() / (3 * use.sum() * T))
    diag = np.linalg.norm(X[0].max(axis=0) - X[0].min(axis=0))
    report = json.loads((written / "report.json").read_text())
    np.testing.assert_allclose(1000 * rms / diag, report["rigidity_error"], rtol=1e-9)


def test_report_fields(segmented, written):
    anim, result, params = segmented
    rep = json.loads((written / "report.json").read_text())
    K = result.n_parts
    assert rep["tool"] == "nearrigid segment" and rep["n_parts"] == K
    assert rep["parameters"] == json.loads(json.dumps(params.to_dict()))
    inp = rep["input"]
    assert (inp["frames"], inp["vertices"], inp["faces"]) == (anim.n_frames, anim.n_vertices, anim.n_faces)
    for key in ("components", "non_manifold_edges", "degenerate_faces", "bbox_min", "bbox_max"):
        assert key in inp
    parts = rep["parts"]
    assert [p["part"] for p in parts] == list(range(K))
    np.testing.assert_array_equal([p["faces"] for p in parts], np.bincount(result.labels, minlength=K))
    tri = anim.frames[0][anim.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    np.testing.assert_allclose([p["area"] for p in parts], np.bincount(result.labels, area, K), rtol=1e-12)
    np.testing.assert_allclose(sum(p["area_fraction"] for p in parts), 1.0, rtol=1e-12)
    np.testing.assert_allclose([p["rigidity_error"] for p in parts], result.rigidity.per_part, rtol=1e-12)
    np.testing.assert_allclose(rep["rigidity_error"], result.rigidity.overall, rtol=1e-12)
    assert rep["coarse"]["faces"] == len(result.coarse.faces)
    tm = rep["timings"]
    assert tm["read"] == 0.25 and tm["write"] > 0
    for k in result.timings:
        assert tm[k] == pytest.approx(result.timings[k])
    np.testing.assert_allclose(tm["total"], sum(v for k, v in tm.items() if "." not in k and k != "total"), rtol=1e-9)
    for pkg in ("python", "numpy", "scipy", "libigl", "open3d", "fast-simplification", "nearrigid"):
        assert isinstance(rep["versions"][pkg], str)
    assert rep["machine"]["cpu_count"] >= 1
    assert rep["note"] == "x"
    assert rep["outputs"]["dir"] == str(written.resolve())
    listed = set(rep["outputs"]["files"])
    on_disk = {str(p.relative_to(written)) for p in written.rglob("*") if p.is_file()}
    assert listed | {MARKER} == on_disk  # the marker, written last, vouches for the report
    assert rep["outputs"]["sizes"] == {f: (written / f).stat().st_size for f in listed - {"report.json"}}
    marker = json.loads((written / MARKER).read_text())
    assert marker["run_id"] == rep["outputs"]["run_id"] and len(marker["run_id"]) == 16


def test_part_meshes_map_back_to_the_input(segmented, written):
    anim, result, _ = segmented
    K = result.n_parts
    idx = np.load(written / "parts" / "index.npz")
    vids, voff, fids, foff = idx["vertex_ids"], idx["vertex_offsets"], idx["face_ids"], idx["face_offsets"]
    assert len(voff) == K + 1 and len(foff) == K + 1
    np.testing.assert_array_equal(np.sort(fids), np.arange(anim.n_faces))  # every face exactly once
    for k in range(K):
        V, F = read_mesh(written / "parts" / f"part_{k:02d}.ply")
        vk, fk = vids[voff[k]:voff[k + 1]], fids[foff[k]:foff[k + 1]]
        assert (result.labels[fk] == k).all() and len(fk) == len(F)
        np.testing.assert_array_equal(vk[F], anim.faces[fk])
        np.testing.assert_allclose(V, anim.frames[0][vk], rtol=0, atol=1e-5)
        assert len(np.unique(F)) == len(V)  # compacted: every vertex used


def test_uncoarsened_result_has_no_coarse_file(tmp_path):
    from nearrigid.testing.synthetic import two_bone_bend

    s = two_bone_bend(n_frames=4)
    anim = Animation(s.frames, s.faces)
    params = PipelineParams(target_faces=10**6)
    result = segment_animation(anim, params)
    out = write_results(tmp_path / "o", anim, result, params)
    r = load_results(out)
    assert r.coarse is None and r.D_computed and r.parts == []
    assert not (out / "coarse.npz").exists() and not (out / "parts").exists()
    np.testing.assert_array_equal(r.labels, result.labels)


def test_summary_text(written):
    rep = json.loads((written / "report.json").read_text())
    text = summary_text(rep, outdir="out/x")
    assert f"{rep['n_parts']} near-rigid parts" in text
    assert f"rigidity error {rep['rigidity_error']:.3f}" in text
    assert "read 0.25" in text and "write" in text
    assert "results in out/x/:" in text and "parts/ (" in text
    assert "\n\n" not in text and not text.endswith("\n")


# ------------------------------------------------------------------------------ OUTDIR rules


def test_existing_results_refused_without_force_and_kept(segmented, tmp_path):
    anim, result, params = segmented
    out = tmp_path / "out"
    out.mkdir()
    (out / "report.json").write_text("old")
    with pytest.raises(OutputDirError, match="--force") as e:
        write_results(out, anim, result, params)
    assert str(out) in str(e.value)
    assert (out / "report.json").read_text() == "old" and leftovers(tmp_path) == []


def test_force_replaces_and_leaves_nothing_behind(segmented, tmp_path):
    anim, result, params = segmented
    out = tmp_path / "out"
    write_results(out, anim, result, params, part_meshes=True)
    write_results(out, anim, result, params, force=True)
    assert not (out / "parts").exists()
    assert (out / "report.json").is_file() and leftovers(tmp_path) == []
    (out / "stale.txt").write_text("mine")  # a file nearrigid did not write: refused, kept
    with pytest.raises(OutputDirError, match=r"holds files nearrigid did not write \(stale.txt\)"):
        write_results(out, anim, result, params, force=True)
    assert (out / "stale.txt").read_text() == "mine"


def test_empty_existing_outdir_is_used(segmented, tmp_path):
    anim, result, params = segmented
    (tmp_path / "out").mkdir()
    write_results(tmp_path / "out", anim, result, params)
    assert (tmp_path / "out" / "labels.npy").is_file() and leftovers(tmp_path) == []


def test_force_never_deletes_a_folder_that_is_not_results(segmented, tmp_path):
    anim, result, params = segmented
    out = tmp_path / "mystuff"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    with pytest.raises(OutputDirError, match="does not look like nearrigid results"):
        write_results(out, anim, result, params, force=True)
    assert (out / "thesis.tex").read_text() == "precious"


def test_failure_while_writing_keeps_old_results_and_cleans_up(segmented, tmp_path, monkeypatch):
    import pipeline.io.outputs as outputs

    anim, result, params = segmented
    out = tmp_path / "out"
    write_results(out, anim, result, params)
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def disk_full(*a, **k):
        raise OSError(28, "No space left on device", str(a[0]))

    monkeypatch.setattr(outputs, "write_ply", disk_full)
    with pytest.raises(OSError, match="No space"):
        write_results(out, anim, result, params, force=True)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    with pytest.raises(OSError):
        write_results(tmp_path / "new", anim, result, params)
    assert not (tmp_path / "new").exists()
    assert leftovers(tmp_path) == []


def test_outdir_may_not_be_or_hold_the_input(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    (folder / "0001.obj").write_text("v 0 0 0\n")
    (folder / "report.json").write_text("{}")
    with pytest.raises(OutputDirError, match="is the input itself"):
        check_outdir(folder, [folder], force=True)
    with pytest.raises(OutputDirError, match="contains the input"):
        check_outdir(tmp_path, [folder / "0001.obj"], force=True)
    with pytest.raises(OutputDirError, match="inside the input folder"):
        check_outdir(folder / "out", [folder])
    with pytest.raises(OutputDirError, match="is not a folder"):
        check_outdir(folder / "0001.obj", [])
    assert check_outdir(tmp_path / "elsewhere", [folder]) == (tmp_path / "elsewhere").resolve()


def test_load_results_names_what_is_missing(written, tmp_path):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(written, broken)
    (broken / "rigid.npz").unlink()
    with pytest.raises(InputError, match="missing rigid.npz") as e:
        load_results(broken)
    assert str(broken) in str(e.value)
    with pytest.raises(InputError, match="no such result folder"):
        load_results(tmp_path / "nothing")


# ------------------------------------------------------------------------------ report / progress


def test_build_report_adds_total_and_colours(segmented):
    anim, result, params = segmented
    colors = part_colors(result.labels, result.pairs)
    rep = build_report(anim, result, params, {"read": 1.0, "segment": 2.0, "segment.features": 1.5}, colors=colors)
    assert rep["timings"]["total"] == pytest.approx(3.0)
    assert rep["parts"][0]["color"] == "#" + "".join(f"{int(round(c * 255)):02x}" for c in colors[0])
    json.dumps(rep)  # plain JSON types only (no numpy)


def test_progress_bars_and_stage_lines(caplog):
    stream = io.StringIO()
    p = stage_progress(stream=stream)
    with caplog.at_level(logging.INFO, logger="nearrigid.cli"):
        bar = p("reading frames")
    assert "reading frames ..." in caplog.text
    bar(1, 3)  # not a terminal: only the final line is drawn
    assert stream.getvalue() == ""
    bar(3, 3)
    assert stream.getvalue() == "\rreading frames [" + "#" * 30 + "] 3/3\n"
    assert stage_progress(quiet=True, stream=stream)("x") is None
    assert [s for s, _ in p.stages] == ["reading frames"]
