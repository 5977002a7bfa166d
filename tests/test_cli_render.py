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
