"""``nearrigid export``, ``segment --export glb``, ``batch --export glb`` and Blender playing the files."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.io.gltf import read_glb
from pipeline.qa.blender_play import aligned_error, blender_playback, rest_alignment
from pipeline.io.writers import write_animation
from helpers import check_posable, one_error_line, run, validate_glb as validate

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("skin", ["rigid", "smooth"])
def test_export_writes_a_valid_glb_and_its_report(segmented, tmp_path, capsys, skin):
    anim, npz, out = segmented
    dest = tmp_path / "sub" / f"{skin}.glb"
    code, stdout, err = run(capsys, "export", out, "-o", dest, "--skin", skin, "--fps", 24)
    assert code == 0, err
    rep = json.loads((dest.parent / f"{skin}.glb.export.json").read_text())
    seg = json.loads((out / "report.json").read_text())
    T, n = anim.frames.shape[:2]
    assert rep["keyframes"] == rep["frames"] == T and rep["fps"] == 24 and rep["skin"] == skin
    assert rep["joints"] == seg["n_parts"] == len(read_glb(dest).joint_names)
    assert rep["file_bytes"] == dest.stat().st_size and rep["raw_cache_bytes"] == T * n * 12
    # The free joints' error is the one report.json states; rotation-only joints cost a little.
    assert rep["free_rigid_error"] == pytest.approx(seg["rigidity_error"], rel=1e-9)
    assert seg["rigidity_error"] <= rep["rotation_only_rigid_error"] <= 1.25 * seg["rigidity_error"]
    if skin == "rigid":
        # The rotation-only rigid skin as fitted, to float32.
        assert rep["error"] == pytest.approx(rep["rotation_only_rigid_error"], rel=1e-3)
    else:
        assert rep["error"] < 0.8 * seg["rigidity_error"] and rep["max_influences"] <= 4
    assert "error of the written animation" in stdout and f"{rep['joints']} joints" in stdout
    assert validate(dest)["numErrors"] == 0


def test_two_exports_into_one_folder_keep_their_own_reports(segmented, tmp_path, capsys):
    _, _, out = segmented
    for name, fps in (("slow", 12), ("fast", 48)):
        code, stdout, err = run(capsys, "export", out, "-o", tmp_path / f"{name}.glb", "--fps", fps)
        assert code == 0, err
        assert f"report: {tmp_path / f'{name}.glb.export.json'}" in stdout
    for name, fps in (("slow", 12), ("fast", 48)):
        rep = json.loads((tmp_path / f"{name}.glb.export.json").read_text())
        assert rep["file"] == str(tmp_path / f"{name}.glb") and rep["fps"] == fps
        times = read_glb(tmp_path / f"{name}.glb").times
        np.testing.assert_allclose(np.diff(times), 1.0 / fps, rtol=1e-6)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fast.glb", "fast.glb.export.json", "slow.glb", "slow.glb.export.json"]


def test_segment_export_puts_the_glb_in_the_result_folder(segmented, tmp_path, capsys):
    anim, npz, _ = segmented
    out = tmp_path / "with-glb"
    code, stdout, err = run(capsys, "segment", npz, "-o", out, "--export", "glb", "--fps", 12)
    assert code == 0, err
    rep = json.loads((out / "report.json").read_text())
    assert {"animation.glb", "animation.glb.export.json"} <= set(rep["outputs"]["files"])
    exp = json.loads((out / "animation.glb.export.json").read_text())
    assert exp["file"] == str(out.resolve() / "animation.glb") and exp["fps"] == 12
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]
    assert "wrote " in stdout and "animation.glb" in stdout


def test_bad_input_one_line_exit_2_no_file(segmented, tmp_path, capsys):
    anim, npz, out = segmented
    dest = tmp_path / "x.glb"
    for argv, needle in [
        (["export", out, "-o", dest, "--fps", "0"], "--fps"),
        (["export", out, "-o", dest, "--fps", "-3"], "--fps"),
        (["export", tmp_path, "-o", dest], "not a `nearrigid segment` result"),
        (["export", out, "-o", tmp_path / "x.txt"], ".glb"),
        (["export", out, "-o", tmp_path], "folder"),
    ]:
        code, _, err = run(capsys, *argv)
        assert code == 2, (argv, err)
        assert needle in one_error_line(err)
        assert not dest.exists() and not (tmp_path / "x.glb.export.json").exists()
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code, _, err = run(capsys, "export", out, "-o", blocker / "a.glb")
    assert code == 2 and str(blocker) in one_error_line(err)
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.geteuid() != 0:  # root writes anywhere; the probe file catches what it cannot
            code, _, err = run(capsys, "export", out, "-o", ro / "a.glb")
            assert code == 2 and "cannot be written" in one_error_line(err)
    finally:
        ro.chmod(0o700)
    code, _, err = run(capsys, "segment", npz, "-o", tmp_path / "never", "--export", "glb", "--fps", "0")
    assert code == 2 and "--fps" in one_error_line(err) and not (tmp_path / "never").exists()


def test_coordinates_beyond_float32_are_refused(segmented, tmp_path, capsys):
    anim, _, _ = segmented
    huge = write_animation(tmp_path / "huge.npz", anim.frames * 1e40, anim.faces, fmt="npz")[0]
    out = tmp_path / "seg"
    assert run(capsys, "segment", huge, "-o", out, "-q")[0] == 0  # segmenting works at any scale ...
    code, _, err = run(capsys, "export", out, "-o", tmp_path / "a.glb")
    assert code == 2 and "float32" in one_error_line(err)  # ... but glTF holds float32
    assert not (tmp_path / "a.glb").exists()


def test_changed_or_missing_input_is_refused(segmented, tmp_path, capsys):
    anim, npz, _ = segmented
    copy = tmp_path / "anim.npz"
    copy.write_bytes(npz.read_bytes())
    out = tmp_path / "seg"
    assert run(capsys, "segment", copy, "-o", out, "-q")[0] == 0
    dest = tmp_path / "a.glb"
    frames = anim.frames.copy()
    frames[3] += 1e-3  # same sizes, other content
    write_animation(copy, frames, anim.faces, fmt="npz")
    code, _, err = run(capsys, "export", out, "-o", dest)
    assert code == 2 and "other frames after the reference pose" in one_error_line(err) and not dest.exists()
    moved = tmp_path / "moved.npz"
    copy.rename(moved)
    code, _, err = run(capsys, "export", out, "-o", dest)
    assert code == 2 and "pass --input" in one_error_line(err) and not dest.exists()
    # The original animation under another name is accepted with --input; the edited one is not.
    code, _, err = run(capsys, "export", out, "-o", dest, "--input", moved)
    assert code == 2 and not dest.exists()
    code, _, err = run(capsys, "export", out, "-o", dest, "--input", npz, "-q")
    assert code == 0, err
    assert dest.exists()


def test_batch_export_resumes_and_isolates_failures(segmented, tmp_path, capsys):
    anim, npz, _ = segmented
    src = tmp_path / "in"
    src.mkdir()
    (src / "good.npz").write_bytes(npz.read_bytes())
    np.savez(src / "bad.npz", frames=np.zeros((3, 4, 3)), faces=np.array([[0, 1, 7]]))
    outroot = tmp_path / "out"
    code, _, err = run(capsys, "batch", src, "-o", outroot, "--jobs", "0", "--export", "glb", "-q")
    assert code != 0  # bad.npz fails ...
    good = outroot / "good"
    assert (good / "animation.glb").is_file() and (good / "animation.glb.export.json").is_file()  # ... good.npz does not
    assert not (outroot / "bad").exists()
    summary = json.loads((outroot / "batch-summary.json").read_text())
    status = {o["name"]: o["status"] for o in summary["items"]}
    assert status == {"good": "done", "bad": "failed"}
    stamp = (good / "animation.glb").stat().st_mtime_ns
    run(capsys, "batch", src / "good.npz", "-o", outroot, "--jobs", "0", "--export", "glb", "-q")
    assert (good / "animation.glb").stat().st_mtime_ns == stamp  # unchanged: skipped
    (good / "animation.glb").unlink()
    run(capsys, "batch", src / "good.npz", "-o", outroot, "--jobs", "0", "--export", "glb", "-q")
    assert (good / "animation.glb").is_file()  # a listed output missing: recomputed
    run(capsys, "batch", src / "good.npz", "-o", outroot, "--jobs", "0", "--export", "glb", "--skin", "smooth", "-q")
    assert json.loads((good / "animation.glb.export.json").read_text())["skin"] == "smooth"  # parameters changed
    code, _, err = run(capsys, "batch", src, "-o", outroot, "--export", "glb", "--fps", "0")
    assert code == 2 and "--fps" in one_error_line(err)


# ------------------------------------------------------------------------------ Blender


@pytest.mark.slow
def test_blender_plays_the_horse_as_the_report_says(shared_data, tmp_path, capsys):
    from pipeline.io.readers import read_animation

    horse = shared_data / "horse-gallop"
    out = tmp_path / "horse"
    code, _, err = run(capsys, "segment", horse, "-o", out, "--export", "glb", "--skin", "smooth", "-q")
    assert code == 0, err
    assert run(capsys, "export", out, "-o", tmp_path / "rigid.glb", "--fps", 25, "-q")[0] == 0
    X = read_animation(horse).frames
    seg = json.loads((out / "report.json").read_text())
    rigidity = seg["rigidity_error"]
    vp = np.load(out / "rigid.npz")["vertex_part"]
    for glb, report in ((tmp_path / "rigid.glb", tmp_path / "rigid.glb.export.json"), (out / "animation.glb", out / "animation.glb.export.json")):
        rep = json.loads(report.read_text())
        played = blender_playback(glb, rep["fps"], tmp_path)
        assert played["frames"].shape[0] == len(X)  # every frame of the action
        assert set(played["keyframes"].tolist()) == {len(X)}  # one key per input frame on every curve
        # Blender turns glTF's +Y up into +Z up: (x, y, z) -> (x, -z, y), undone by the alignment.
        np.testing.assert_allclose(rest_alignment(played["rest"], X[0]), [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-6)
        err = aligned_error(played["rest"], played["frames"], X, vp >= 0)
        assert err == pytest.approx(rep["error"], rel=0.01), (glb.name, err, rep["error"])
        if rep["skin"] == "rigid":
            assert err <= 1.25 * rigidity  # rotation-only joints (the free ones: rigidity)
        else:
            assert err < 0.75 * rigidity
        check_bone_curves(played, read_glb(glb))
        check_posable(read_glb(glb), min_pairs=4)
        assert validate(glb)["numErrors"] == 0


def check_bone_curves(played, glb):
    """In Blender every non-root pose bone's location curves are constant (or absent) while its
    rotation curves carry the motion; the root's location moves."""
    import re

    root = glb.joint_names[int(np.flatnonzero(glb.parents < 0)[0])]
    spans = {}
    for path, span in zip(played["curve_paths"].tolist(), played["curve_spans"].tolist()):
        m = re.fullmatch(r'pose\.bones\["(.+)"\]\.(location|rotation_quaternion)', path)
        assert m, path
        spans.setdefault(m.group(2), {}).setdefault(m.group(1), []).append(span)
    size = float(np.abs(glb.positions).max())
    for bone, s in spans.get("location", {}).items():
        if bone != root:
            assert max(s) < 1e-5 * size, (bone, s)
    assert max(spans["location"][root]) > 1e-3 * size
    turning = [b for b, s in spans["rotation_quaternion"].items() if b != root and max(s) > 1e-2]
    assert len(turning) >= len(glb.joint_names) // 2, spans["rotation_quaternion"]


def test_smooth_export_counts_its_alternations_and_is_silent_with_quiet(segmented, tmp_path, capsys):
    from nearrigid.constants import SKIN_ITERATIONS

    anim, npz, out = segmented
    code, _, err = run(capsys, "export", out, "-o", tmp_path / "s.glb", "--skin", "smooth")
    assert code == 0, err
    bar = [line for line in err.replace("\r", "\n").splitlines() if line.startswith("smooth skin (SSDR)")]
    assert bar and bar[-1].endswith(f"{SKIN_ITERATIONS}/{SKIN_ITERATIONS}"), err
    code, stdout, err = run(capsys, "export", out, "-o", tmp_path / "q.glb", "--skin", "smooth", "-q")
    assert code == 0 and err == "", err
