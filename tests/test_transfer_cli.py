import numpy as np

from nearrigid.synthetic import articulated_animation
from pipeline.cli import main
from pipeline.readers import read_animation, read_mesh
from pipeline.writers import write_obj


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
