import numpy as np

from nearrigid.testing.synthetic import articulated_animation
from pipeline.cli import main
from pipeline.qa.image_io import read_png


def _npz(tmp_path):
    anim = articulated_animation("quadruped", n_frames=6, target_faces=1500)
    path = tmp_path / "anim.npz"
    np.savez(path, frames=anim.frames, faces=anim.faces)
    return path


def test_segment_render_and_render_command_write_the_same_sheet(tmp_path):
    src = _npz(tmp_path)
    out = tmp_path / "out"
    assert main(["segment", str(src), "-o", str(out), "--render", "--quiet"]) == 0
    sheet = read_png(out / "sheet.png")
    assert sheet.ndim == 3 and sheet.shape[0] > 200 and sheet.shape[1] > 600
    again = tmp_path / "again.png"
    assert main(["render", str(out), "-o", str(again), "--quiet"]) == 0
    np.testing.assert_array_equal(read_png(again), sheet)
    # Moved input: the recorded path is gone, --input says where it is now.
    moved = tmp_path / "moved.npz"
    src.rename(moved)
    assert main(["render", str(out), "-o", str(tmp_path / "x.png"), "--quiet"]) == 2
    assert main(["render", str(out), "-o", str(tmp_path / "x.png"), "--input", str(moved), "--quiet"]) == 0


def test_view_without_a_display_is_one_line_error(tmp_path, monkeypatch, capsys):
    src = _npz(tmp_path)
    out = tmp_path / "out"
    assert main(["segment", str(src), "-o", str(out), "--quiet"]) == 0
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert sum(line.startswith("nearrigid: error:") for line in err.splitlines()) == 1


def _read_segments_ply(path):
    """Vertices, faces and face colours of the binary PLY ``write_results`` writes (header checked)."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode()
    assert "property list uchar int vertex_indices\nproperty uchar red" in header
    n = int(header.split("element vertex ")[1].split()[0])
    m = int(header.split("element face ")[1].split()[0])
    vert = np.frombuffer(data, dtype=[("p", "<f4", 3), ("c", "u1", 3)], count=n, offset=end)
    face = np.frombuffer(data, dtype=[("k", "u1"), ("i", "<i4", 3), ("c", "u1", 3)], count=m, offset=end + vert.nbytes)
    assert np.all(face["k"] == 3)
    return vert["p"].astype(np.float64), face["i"].astype(np.int64), face["c"].astype(np.float64)


def test_render_and_view_options_and_segments_ply_colours(tmp_path, capsys):
    from nearrigid.paper.dual_graph import dual_graph
    from pipeline.qa.palette import part_adjacency

    src = _npz(tmp_path)
    out = tmp_path / "out"
    assert main(["segment", str(src), "-o", str(out), "--quiet"]) == 0
    labels = np.load(out / "labels.npy")
    V, F, rgb = _read_segments_ply(out / "segments.ply")
    adj = part_adjacency(labels, dual_graph(V, F).pairs)
    first = np.array([np.flatnonzero(labels == k)[0] for k in range(labels.max() + 1)])
    part_rgb = rgb[first]
    assert np.linalg.norm(part_rgb[adj[:, 0]] - part_rgb[adj[:, 1]], axis=1).min() >= 80
    sheets = {}
    for view in ("auto", "front", "back", "top", "1,0,0"):
        path = tmp_path / f"{view.replace(',', '_')}.png"
        assert main(["render", str(out), "-o", str(path), "--quiet", "--view", view, "--columns", "2"]) == 0
        sheets[view] = read_png(path)
    assert not np.array_equal(sheets["front"], sheets["back"]) and not np.array_equal(sheets["auto"], sheets["top"])
    capsys.readouterr()
    assert main(["render", str(out), "-o", str(tmp_path / "bad.png"), "--view", "sideways"]) == 2
    err = capsys.readouterr().err
    assert "--view" in err and "Traceback" not in err and not (tmp_path / "bad.png").exists()


def test_render_on_a_transfer_result_shows_source_and_target_side_by_side(tmp_path):
    from pipeline.io.writers import write_obj
    from pipeline.qa.display import load_for_display

    anim = articulated_animation("quadruped", n_frames=5, target_faces=1200)
    src = tmp_path / "anim.npz"
    np.savez(src, frames=anim.frames, faces=anim.faces)
    target = tmp_path / "target.obj"
    write_obj(target, anim.frames[0] * np.array([1.0, 1.4, 0.8]), anim.faces)
    out = tmp_path / "moved"
    assert main(["transfer", str(src), "--target", str(target), "-o", str(out), "--quiet"]) == 0
    assert main(["render", str(out), "-o", str(tmp_path / "t.png"), "--quiet", "--columns", "3"]) == 0
    sheet = read_png(tmp_path / "t.png")
    assert sheet.shape[1] == 3 * 320
    shown = load_for_display(out)
    n, m = anim.frames.shape[1], len(anim.faces)
    assert shown.frames.shape == (5, 2 * n, 3) and len(shown.faces) == 2 * m
    np.testing.assert_array_equal(shown.figures, np.repeat([0, 1], m))
    np.testing.assert_array_equal(shown.labels[:m], np.load(out / "source_labels.npy"))
    np.testing.assert_array_equal(shown.labels[m:], np.load(out / "labels.npy"))
    # Side by side along the camera's right, never overlapping; the source is exactly as read.
    np.testing.assert_allclose(shown.frames[:, :n], anim.frames, rtol=0, atol=1e-9 * np.ptp(anim.frames))
    up, view_dir = shown.axes
    right = np.cross(up, view_dir)
    a, b = shown.frames[:, :n] @ right, shown.frames[:, n:] @ right
    assert np.all(b.min(axis=1) > a.max(axis=1))
    # Every part numbered on both figures: the first tile has each visible part's number twice.
    from pipeline.qa.camera import tile_cameras
    from pipeline.qa.raster import face_buffer
    from pipeline.qa.render import label_positions
    from nearrigid.unit_frame import unit_frame

    U = unit_frame(shown.frames[0]).to_unit(shown.frames)
    cam = tile_cameras(U, [0], aspect=320 / 240, view_dir=view_dir, up=up)[0]
    pos = label_positions(face_buffer(U[0], shown.faces, cam, (320, 240)).owner, shown.labels + 100 * shown.figures)
    assert (pos[:, 0] < 100).sum() >= 8 and (pos[:, 0] >= 100).sum() >= 8


def test_summary_names_large_parts_that_move_rigidly():
    from pipeline.report import summary_text

    parts = [{"part": k, "faces": 100, "area_fraction": a, "rigidity_error": e}
             for k, (a, e) in enumerate([(0.35, 0.4), (0.3, 2.0), (0.2, 1.0), (0.15, 0.1)])]
    report = {"input": {"source": "x.npz", "frames": 5, "vertices": 10, "faces": 400}, "n_parts": 4,
              "rigidity_error": 1.0, "parts": parts}
    lines = summary_text(report).splitlines()
    # Large (>= 20 % of the area) and at most the median error (0.7): part 0 only; part 3 is small,
    # part 1 moves non-rigidly, part 2 is above the median.
    assert [line for line in lines if "moves rigidly" in line] == [
        "part 0: 35 % of the area, moves rigidly in this clip \u2014 not split"]
