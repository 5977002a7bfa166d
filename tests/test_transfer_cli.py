import numpy as np
import pytest

from nearrigid.testing.synthetic import articulated_animation
from pipeline.cli import main
from pipeline.io.readers import read_animation, read_mesh
from pipeline.io.writers import write_obj


def test_transfer_command_onto_a_same_connectivity_target(tmp_path, capsys):
    anim = articulated_animation("chain", n_frames=5, target_faces=800)
    src = tmp_path / "src.npz"
    np.savez(src, frames=anim.frames, faces=anim.faces)
    target = tmp_path / "target.obj"
    write_obj(target, anim.frames[0] * np.array([1.0, 1.5, 1.5]), anim.faces)
    out = tmp_path / "out"
    assert main(["transfer", str(src), "--target", str(target), "-o", str(out), "--quiet"]) == 0
    produced = read_animation(out / "transferred.npz")
    V_t, F_t = read_mesh(target)
    np.testing.assert_array_equal(produced.faces, F_t)
    assert produced.frames.shape == (anim.frames.shape[0], len(V_t), 3)
    assert np.all(np.isfinite(produced.frames))
    labels = np.load(out / "labels.npy")
    assert labels.shape == (len(F_t),) and labels.max() >= 1
    # Frame 0 reproduces the target's own rest pose up to translation.
    d = produced.frames[0] - V_t
    np.testing.assert_allclose(d - d.mean(axis=0), 0.0, atol=1e-6 * np.ptp(V_t))


@pytest.mark.parametrize("plain", [True, False])
def test_transfer_onto_a_uniformly_scaled_copy_scales_every_frame(tmp_path, capsys, plain):
    """Gradients of a target ``s * rest`` equal the source's, so every transferred frame is ``s``
    times the source frame, up to a translation (uniform scaling commutes with the rotations)."""
    anim = articulated_animation("chain", n_frames=5, target_faces=800)
    src = tmp_path / "src.npz"
    np.savez(src, frames=anim.frames, faces=anim.faces)
    target = tmp_path / "target.obj"
    write_obj(target, 2.0 * anim.frames[0] + np.array([5.0, 0, 0]), anim.faces)
    out = tmp_path / "out"
    args = ["transfer", str(src), "--target", str(target), "-o", str(out), "--quiet"] + (["--plain"] if plain else [])
    assert main(args) == 0
    produced = read_animation(out / "transferred.npz").frames
    want = 2.0 * anim.frames
    d = (produced - produced.mean(axis=1, keepdims=True)) - (want - want.mean(axis=1, keepdims=True))
    np.testing.assert_allclose(d, 0.0, atol=1e-6 * np.ptp(want))
    # The source really moves: a transfer that returned the rest pose would fail above.
    assert np.abs(anim.frames[-1] - anim.frames[0]).max() > 0.1 * np.ptp(anim.frames[0])


def test_transfer_command_reports_a_missing_target_in_one_line(tmp_path, capsys):
    anim = articulated_animation("two_bone", n_frames=3, target_faces=400)
    src = tmp_path / "src.npz"
    np.savez(src, frames=anim.frames, faces=anim.faces)
    code = main(["transfer", str(src), "--target", str(tmp_path / "nope.obj"), "-o", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2
    errors = [line for line in err.splitlines() if line.startswith("nearrigid: error:")]
    assert len(errors) == 1 and "nope.obj" in errors[0]
    assert "Traceback" not in err


def _obj_source(folder, anim, n_frames):
    folder.mkdir()
    for t in range(n_frames):
        write_obj(folder / ("rest.obj" if t == 0 else f"{t:04d}.obj"), anim.frames[t], anim.faces)
    return folder


def test_transfer_output_folder_is_replaced_whole_and_only_with_force(tmp_path, capsys):
    """A rerun never mixes old and new frames; without --force an earlier result is kept."""
    anim = articulated_animation("two_bone", n_frames=4, target_faces=400)
    target = tmp_path / "target.obj"
    write_obj(target, anim.frames[0] * 1.2, anim.faces)
    out = tmp_path / "out"
    assert main(["transfer", str(_obj_source(tmp_path / "long", anim, 4)), "--target", str(target),
                 "-o", str(out), "--plain", "--quiet"]) == 0
    assert len(list((out / "frames").glob("*.obj"))) == 4
    before = {p.name: p.stat().st_mtime_ns for p in (out / "frames").iterdir()}

    short = _obj_source(tmp_path / "short", anim, 2)
    code = main(["transfer", str(short), "--target", str(target), "-o", str(out), "--plain", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "--force" in err and "Traceback" not in err
    assert {p.name: p.stat().st_mtime_ns for p in (out / "frames").iterdir()} == before

    assert main(["transfer", str(short), "--target", str(target), "-o", str(out), "--plain", "--quiet", "--force"]) == 0
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["target_from_0001.obj", "target_from_rest.obj"]  # the target in each source frame
    assert not (out / "labels.npy").exists()  # --plain writes no labels; none are left over
    assert read_animation(out / "frames").n_frames == 2
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name or ".old-" in p.name]


def test_transfer_refuses_an_output_inside_its_input(tmp_path, capsys):
    anim = articulated_animation("two_bone", n_frames=3, target_faces=400)
    src = _obj_source(tmp_path / "src", anim, 3)
    target = tmp_path / "target.obj"
    write_obj(target, anim.frames[0], anim.faces)
    listing = sorted(p.name for p in src.iterdir())
    code = main(["transfer", str(src), "--target", str(target), "-o", str(src / "out"), "--plain", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "inside the input folder" in err
    assert sorted(p.name for p in src.iterdir()) == listing


def test_transfer_correction_option_is_recorded(tmp_path, capsys):
    import json

    anim = articulated_animation("chain", n_frames=4, target_faces=600)
    src = tmp_path / "src.npz"
    np.savez(src, frames=anim.frames, faces=anim.faces)
    target = tmp_path / "target.obj"
    write_obj(target, anim.frames[2] * np.array([1.0, 1.3, 1.3]), anim.faces)  # posed: parts turn differently
    results = {}
    for correction in ("parts", "smooth"):
        out = tmp_path / correction
        assert main(["transfer", str(src), "--target", str(target), "-o", str(out), "--quiet",
                     "--correction", correction]) == 0
        assert json.loads((out / "report.json").read_text())["correction"] == correction
        results[correction] = read_animation(out / "transferred.npz").frames
    # The blend changes the result only near part boundaries, and only a little.
    d = np.linalg.norm(results["parts"] - results["smooth"], axis=2)
    assert 0 < d.max() < 0.05 * np.ptp(anim.frames[0], axis=0).max()
    code = main(["transfer", str(src), "--target", str(target), "-o", str(tmp_path / "x"), "--correction", "quat"])
    assert code == 2 and "--correction" in capsys.readouterr().err


def test_transfer_refuses_bad_markers_in_one_line_and_writes_nothing(tmp_path, capsys):
    anim = articulated_animation("two_bone", n_frames=3, target_faces=400)
    src = tmp_path / "src.npz"
    np.savez(src, frames=anim.frames, faces=anim.faces)
    target = tmp_path / "target.obj"
    write_obj(target, anim.frames[0] * 1.1, anim.faces)
    n = len(anim.frames[0])
    cases = {
        "range.cons": (f"2\n0, 1\n3, {n}\n", f"pair 2 has target vertex {n}, out of range"),
        "twice.cons": ("2\n4, 1\n4, 2\n", "pairs 1 and 2 both use source vertex 4"),
        "count.cons": ("3\n0, 1\n2, 3\n", "header says 3 marker pairs, found 2"),
    }
    for name, (text, message) in cases.items():
        (tmp_path / name).write_text(text)
        out = tmp_path / f"out-{name}"
        code = main(["transfer", str(src), "--target", str(target), "--markers", str(tmp_path / name), "-o", str(out),
                     "--quiet"])
        err = capsys.readouterr().err
        lines = [line for line in err.splitlines() if line.strip()]
        assert code == 2 and len(lines) == 1 and name in lines[0] and message in lines[0], err
        assert not out.exists() and not list(tmp_path.glob(f"out-{name}*"))


def test_transfer_command_posed_onto_the_character_in_a_left_out_pose(tmp_path, capsys):
    """``--correction posed``: the chain in a pose its source animation does not hold comes back
    in every source frame (the truth is the source itself)."""
    anim = articulated_animation("chain", n_frames=6, target_faces=800)
    src = tmp_path / "src.npz"
    np.savez(src, frames=anim.frames[:5], faces=anim.faces)
    target = tmp_path / "chain-05.obj"
    write_obj(target, anim.frames[5], anim.faces)
    out = tmp_path / "out"
    assert main(["transfer", str(src), "--target", str(target), "-o", str(out), "--quiet", "--correction", "posed"]) == 0
    produced = read_animation(out / "transferred.npz")
    assert produced.frame_names[0].startswith("chain-05_from_")
    np.testing.assert_allclose(produced.frames, anim.frames[:5], atol=1e-3 * np.ptp(anim.frames[0]))
