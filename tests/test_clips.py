"""Several clips of one character: `segment CLIP_A CLIP_B ...`, report.json's clips, one glTF animation per clip."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.animation import Animation
from pipeline.cli import main
from pipeline.errors import InputError
from pipeline.io.clips import clip_inputs, clip_name, clip_scale, unique_names
from pipeline.io.gltf import read_glb, skin_motions
from pipeline.io.readers import read_animation
from pipeline.io.writers import write_animation
from helpers import validate_glb as validate

SPLIT = 6  # the synthetic animation's frames 0..5 are clip "walk", 6..9 clip "run"


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.startswith("nearrigid: error: ")]
    assert len(lines) == 1, err
    return lines[0]


def skinned(glb) -> np.ndarray:
    """``(T, n, 3)``: the file's rest mesh moved by its (chosen) animation, as a glTF player does."""
    R, t = skin_motions(glb)
    P = glb.positions.astype(np.float64)
    W = glb.weights.astype(np.float64)
    out = np.zeros((R.shape[1],) + P.shape)
    for j in range(glb.joints.shape[1]):  # four influences
        k = glb.joints[:, j]
        out += W[None, :, j, None] * (np.einsum("vtab,vb->tva", R[k], P) + t[k].transpose(1, 0, 2))
    return out


@pytest.fixture(scope="module")
def quadruped():
    from nearrigid.testing.synthetic import articulated_animation

    return articulated_animation("quadruped", n_frames=10, target_faces=1500, seed=3)


@pytest.fixture(scope="module")
def npz_clips(quadruped, tmp_path_factory):
    """The animation as one .npz and as two clip files split at SPLIT, and the three results."""
    base = tmp_path_factory.mktemp("clips")
    X, F = quadruped.frames, quadruped.faces
    whole = write_animation(base / "whole.npz", X, F, fmt="npz")[0]
    walk = write_animation(base / "walk.npz", X[:SPLIT], F, fmt="npz")[0]
    runs = write_animation(base / "run.npz", X[SPLIT:], F, fmt="npz")[0]
    assert main(["segment", str(whole), "-o", str(base / "whole"), "-q", "--export", "glb"]) == 0
    assert main(["segment", str(walk), str(runs), "-o", str(base / "two"), "-q", "--export", "glb"]) == 0
    return base, walk, runs


# ------------------------------------------------------------------------------ grouping


def test_every_input_is_one_clip_and_frame_files_are_one(tmp_path):
    a, b = tmp_path / "walk", tmp_path / "run"
    a.mkdir(), b.mkdir()
    assert clip_inputs([str(a), str(b)]) == [[str(a)], [str(b)]]
    assert clip_inputs(["x.pc2", "m.obj", str(a), "y.npz"]) == [["x.pc2", "m.obj"], [str(a)], ["y.npz"]]
    assert clip_inputs(["f1.obj", "f2.obj", "f3.obj"]) == [["f1.obj", "f2.obj", "f3.obj"]]
    assert clip_inputs(None, frames=["f1.obj", "f2.obj"]) == [["f1.obj", "f2.obj"]]
    assert clip_inputs([str(a / "*.obj"), str(b)]) == [[str(a / "*.obj")], [str(b)]]
    with pytest.raises(InputError, match=r"f1\.obj: a mesh file among several clips"):
        clip_inputs([str(a), "f1.obj"])
    with pytest.raises(InputError, match=r"--frames: .*not with INPUT"):
        clip_inputs([str(a)], frames=["f1.obj"])
    assert clip_name([str(a)]) == "walk" and clip_name([str(tmp_path / "run.npz")]) == "run"
    assert clip_name(["x.pc2", "m.obj"]) == "x" and clip_name([str(a / "f_*.obj")]) == "walk"
    assert clip_name([str(b / "f1.obj"), str(b / "f2.obj")]) == "run"
    assert unique_names(["walk", "walk", "run", "walk"]) == ["walk", "walk-2", "run", "walk-3"]


def test_clip_scale_finds_other_units_and_ignores_poses(quadruped):
    X, F = quadruped.frames, quadruped.faces
    assert clip_scale(X[0], X[7], F) == 1.0  # another pose, same units
    assert clip_scale(X[0], 2.5 * X[7], F) == pytest.approx(0.4, rel=1e-9)


# ------------------------------------------------------------------------------ synthetic clips


def test_two_clips_segment_all_frames_and_export_one_animation_each(quadruped, npz_clips):
    base, walk, runs = npz_clips
    X, F = quadruped.frames, quadruped.faces
    two, whole = base / "two", base / "whole"
    rep = json.loads((two / "report.json").read_text())
    clips = rep["clips"]
    assert [c["name"] for c in clips] == ["walk", "run"]
    assert [(c["start"], c["stop"], c["frames"]) for c in clips] == [(0, SPLIT, SPLIT), (SPLIT, 10, 10 - SPLIT)]
    assert [c["inputs"] for c in clips] == [[str(walk)], [str(runs)]] and [c["scale"] for c in clips] == [1.0, 1.0]
    assert clips[1]["content_sha256"] == Animation(X[SPLIT:], F).digest()
    assert rep["input"]["frame_names"][SPLIT] == "run/0000"
    # One segmentation over every frame of both clips: the same as the one animation's.
    np.testing.assert_array_equal(np.load(two / "labels.npy"), np.load(whole / "labels.npy"))
    assert np.load(two / "rigid.npz")["R"].shape[1] == 10

    glb_path = two / "animation.glb"
    assert validate(glb_path)["numErrors"] == 0
    doc_one = read_glb(glb_path)
    assert doc_one.animation_names == ["walk", "run"]
    export = json.loads((two / "animation.glb.export.json").read_text())
    whole_keys = read_glb(whole / "animation.glb")
    for i, (name, lo, hi) in enumerate((("walk", 0, SPLIT), ("run", SPLIT, 10))):
        glb = read_glb(glb_path, animation=name)
        assert len(glb.times) == hi - lo and glb.times[0] == 0.0
        np.testing.assert_allclose(np.diff(glb.times), 1 / 30, rtol=1e-6)
        # The clip's keys are the single animation's keys over the clip's frames ...
        np.testing.assert_allclose(glb.rotations, whole_keys.rotations[:, lo:hi], atol=1e-6)
        np.testing.assert_allclose(glb.translations, whole_keys.translations[:, lo:hi], atol=1e-6)
        # ... and reproduce the clip's frames within the error the export states for it.
        diag = float(np.linalg.norm(X[0].max(0) - X[0].min(0)))
        played = skinned(glb)
        e = 1000 * np.sqrt(((played - X[lo:hi]) ** 2).sum() / (3 * X.shape[1] * (hi - lo))) / diag
        assert export["clips"][i]["name"] == name and export["clips"][i]["keyframes"] == hi - lo
        assert e == pytest.approx(export["clips"][i]["error"], rel=1e-3, abs=1e-4)
        assert e < 2 * json.loads((two / "report.json").read_text())["rigidity_error"] + 0.05
    with pytest.raises(InputError, match=r"no animation named 'jump' \(it has 'walk', 'run'\)"):
        read_glb(glb_path, animation="jump")


def test_a_clip_in_other_units_is_scaled_to_the_first(quadruped, npz_clips, tmp_path, capsys):
    base, walk, _ = npz_clips
    X, F = quadruped.frames, quadruped.faces
    big = write_animation(tmp_path / "run.npz", 2.5 * X[SPLIT:], F, fmt="npz")[0]
    code, _, err = run(capsys, "segment", walk, big, "-o", tmp_path / "out", "--export", "glb")
    assert code == 0, err
    assert "clip run is in other units than walk" in err
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["clips"][1]["scale"] == pytest.approx(0.4, rel=1e-9)
    np.testing.assert_array_equal(np.load(tmp_path / "out" / "labels.npy"), np.load(base / "two" / "labels.npy"))
    ours = json.loads((tmp_path / "out" / "animation.glb.export.json").read_text())["clips"]
    theirs = json.loads((base / "two" / "animation.glb.export.json").read_text())["clips"]
    np.testing.assert_allclose([c["error"] for c in ours], [c["error"] for c in theirs], rtol=1e-4, atol=1e-5)
    # export re-reads the clip and applies the recorded factor again
    assert run(capsys, "export", tmp_path / "out", "-o", tmp_path / "again.glb", "-q")[0] == 0


def test_a_clip_with_other_connectivity_is_one_line_naming_it(quadruped, npz_clips, tmp_path, capsys):
    from nearrigid.testing.synthetic import articulated_animation

    _, walk, _ = npz_clips
    X, F = quadruped.frames, quadruped.faces
    rolled = write_animation(tmp_path / "rolled.npz", X[SPLIT:], np.roll(F, 1, axis=1), fmt="npz")[0]
    chain = articulated_animation("chain", n_frames=3, target_faces=500)
    other = write_animation(tmp_path / "chain.npz", chain.frames, chain.faces, fmt="npz")[0]
    for clip, what in ((rolled, rf"clip rolled does not share the first clip's \(walk\) connectivity: {len(F)} faces differ"),
                       (other, rf"clip chain does not share .*: {chain.frames.shape[1]} vertices / {len(chain.faces)} faces, "
                               rf"walk has {X.shape[1]} / {len(F)}")):
        out = tmp_path / f"out-{clip.stem}"
        code, _, err = run(capsys, "segment", walk, clip, "-o", out)
        assert code == 2
        line = one_error_line(err)
        assert line.startswith(f"nearrigid: error: {clip}: ") and __import__("re").search(what, line), line
        assert not out.exists()


# ------------------------------------------------------------------------------ folders, globs, --frames


@pytest.fixture()
def folders(quadruped, tmp_path):
    X, F = quadruped.frames, quadruped.faces
    a, b = tmp_path / "walk", tmp_path / "run"
    write_animation(a, X[:SPLIT], F, names=["rest"] + [f"{t:04d}" for t in range(1, SPLIT)])
    write_animation(b, X[SPLIT:], F, names=["start"] + [f"{t:04d}" for t in range(SPLIT + 1, 10)])
    return a, b


def test_two_folders_are_two_clips_and_export_reads_both_again(folders, tmp_path, capsys):
    a, b = folders
    out = tmp_path / "out"
    code, _, err = run(capsys, "segment", a, b, "-o", out, "-q")
    assert code == 0, err
    rep = json.loads((out / "report.json").read_text())
    assert [(c["name"], c["frames"]) for c in rep["clips"]] == [("walk", SPLIT), ("run", 10 - SPLIT)]
    assert rep["input"]["frame_names"][:2] == ["walk/rest", "walk/0001"] and rep["input"]["frame_names"][SPLIT] == "run/start"
    code, stdout, err = run(capsys, "export", out, "-o", tmp_path / "f.glb")
    assert code == 0, err
    assert "clip walk: 6 keyframes" in stdout and "clip run: 4 keyframes" in stdout
    assert read_glb(tmp_path / "f.glb").animation_names == ["walk", "run"]
    from pipeline.qa.display import load_for_display

    np.testing.assert_array_equal(load_for_display(out).frames, np.concatenate([read_animation(a).frames,
                                                                                   read_animation(b).frames]))
    # Elsewhere two folders are refused, never read as one list of frame files.
    code, _, err = run(capsys, "info", a, b)
    assert code == 2 and f"{b}: a second folder after {a}: a folder is one animation" in one_error_line(err)

    moved = tmp_path / "moved-run"
    shutil.move(b, moved)
    code, _, err = run(capsys, "export", out, "-o", tmp_path / "g.glb")
    assert code == 2 and f"{b}: no such file or folder (clip run of {out}; pass --input if it moved)" in one_error_line(err)
    assert not (tmp_path / "g.glb").exists()
    code, _, err = run(capsys, "export", out, "-o", tmp_path / "g.glb", "--input", a)
    assert code == 2 and "--input: 1 clips given; " in one_error_line(err) and "(walk, run)" in err
    assert run(capsys, "export", out, "-o", tmp_path / "g.glb", "--input", a, moved, "-q")[0] == 0

    frame = moved / "0008.obj"
    lines = frame.read_text().splitlines()
    i = next(i for i, ln in enumerate(lines) if ln.startswith("v "))
    x = lines[i].split()
    lines[i] = " ".join(["v", repr(float(x[1]) + 1e-3)] + x[2:])  # one coordinate moved by 1e-3
    frame.write_text("\n".join(lines) + "\n")
    code, _, err = run(capsys, "export", out, "-o", tmp_path / "h.glb", "--input", a, moved)
    assert code == 2 and "is not the clip run" in one_error_line(err) and str(moved) in err
    assert not (tmp_path / "h.glb").exists()


def test_a_glob_or_frames_or_a_file_list_is_one_clip(folders, tmp_path, capsys):
    a, _ = folders
    files = sorted(str(p) for p in a.glob("*.obj"))
    runs = {"glob": [str(a / "*.obj")], "frames": ["--frames", *files, "--reference", a / "rest.obj"], "list": files}
    labels = {}
    for how, args in runs.items():
        out = tmp_path / how
        code, _, err = run(capsys, "segment", *args, "-o", out, "-q")
        assert code == 0, (how, err)
        clips = json.loads((out / "report.json").read_text())["clips"]
        assert [(c["name"], c["frames"]) for c in clips] == [("walk", SPLIT)], how
        labels[how] = np.load(out / "labels.npy")
        # the recorded inputs read again: export needs no --input
        assert run(capsys, "export", out, "-o", tmp_path / f"{how}.glb", "-q")[0] == 0, how
        assert read_glb(tmp_path / f"{how}.glb").animation_names == ["walk"]
    np.testing.assert_array_equal(labels["glob"], labels["frames"])
    np.testing.assert_array_equal(labels["glob"], labels["list"])
    code, _, err = run(capsys, "segment", a, files[1], "-o", tmp_path / "mixed")
    assert code == 2 and "a mesh file among several clips" in one_error_line(err)
    assert not (tmp_path / "mixed").exists()


# ------------------------------------------------------------------------------ the horse, in Blender


@pytest.mark.slow
def test_horse_gallop_and_poses_give_one_skin_with_two_animations_blender_plays(shared_data, tmp_path, capsys):
    from pipeline.qa.blender_play import aligned_error, blender_playback

    gallop, poses = read_animation(shared_data / "horse-gallop"), read_animation(shared_data / "horse-poses")
    np.testing.assert_array_equal(gallop.faces, poses.faces)  # one connectivity (horse-poses in other units)
    out = tmp_path / "horse"
    code, _, err = run(capsys, "segment", shared_data / "horse-gallop", shared_data / "horse-poses", "-o", out,
                       "--export", "glb", "--skin", "smooth")
    assert code == 0, err
    rep = json.loads((out / "animation.glb.export.json").read_text())
    glb = out / "animation.glb"
    assert validate(glb)["numErrors"] == 0
    doc = json.loads(glb.read_bytes()[20:20 + int.from_bytes(glb.read_bytes()[12:16], "little")])
    assert len(doc["skins"]) == 1 and [a["name"] for a in doc["animations"]] == ["horse-gallop", "horse-poses"]
    scale = json.loads((out / "report.json").read_text())["clips"][1]["scale"]
    vp = np.load(out / "rigid.npz")["vertex_part"]
    for i, (clip, X) in enumerate(((rep["clips"][0], gallop.frames), (rep["clips"][1], poses.frames * scale))):
        assert clip["keyframes"] == len(X) == (49, 11)[i]
        played = blender_playback(glb, rep["fps"], tmp_path, animation=clip["name"])
        assert set(played["keyframes"].tolist()) == {len(X)}
        err = aligned_error(played["rest"], played["frames"], X, vp >= 0, reference=gallop.frames[0])
        assert err == pytest.approx(clip["error"], rel=0.01), (clip, err)
        assert err < json.loads((out / "report.json").read_text())["rigidity_error"]


def test_a_point_cache_with_its_mesh_is_one_clip(quadruped, folders, tmp_path, capsys):
    import struct

    X, F = quadruped.frames, quadruped.faces
    a, _ = folders
    mesh = write_animation(tmp_path / "m", X[SPLIT:SPLIT + 1], F, names=["run_mesh"])[0]
    samples = X[SPLIT + 1:].astype("<f4")
    pc2 = tmp_path / "run.pc2"
    pc2.write_bytes(struct.pack("<12siiffi", b"POINTCACHE2\0", 1, X.shape[1], 0.0, 1.0, len(samples)) + samples.tobytes())
    out = tmp_path / "out"
    code, _, err = run(capsys, "segment", a, pc2, mesh, "-o", out, "-q", "--export", "glb")
    assert code == 0, err
    clips = json.loads((out / "report.json").read_text())["clips"]
    assert [(c["name"], c["frames"], c["inputs"]) for c in clips] == [("walk", SPLIT, [str(a)]),
                                                                     ("run", 10 - SPLIT, [str(pc2), str(mesh)])]
    assert run(capsys, "export", out, "-o", tmp_path / "again.glb", "-q")[0] == 0
    assert [len(read_glb(tmp_path / "again.glb", animation=i).times) for i in (0, 1)] == [SPLIT, 10 - SPLIT]


def test_a_several_clip_result_exports_to_usd_per_clip_and_is_refused_for_fbx(npz_clips, tmp_path, capsys):
    """USD carries one SkelAnimation per clip and the report an error per clip; FBX (one take here)
    refuses a several-clip result in one line naming the file, and writes nothing."""
    base, _, _ = npz_clips
    code, _, err = run(capsys, "export", base / "two", "-o", tmp_path / "two.usda", "-q")
    assert code == 0, err
    rep = json.loads((tmp_path / "two.usda.export.json").read_text())
    assert rep["format"] == "usd" and [c["name"] for c in rep["clips"]] == ["walk", "run"]
    assert [c["frames"] for c in rep["clips"]] == [SPLIT, 10 - SPLIT]
    assert all(c["error"] <= 2 * rep["error"] + 1e-9 for c in rep["clips"])
    from pxr import Usd

    stage = Usd.Stage.Open(str(tmp_path / "two.usda"))
    animations = [str(p.GetPath()) for p in stage.Traverse() if p.GetTypeName() == "SkelAnimation"]
    assert animations == ["/Rig/Skeleton/Animation", "/Rig/Clips/walk", "/Rig/Clips/run"]
    assert stage.GetPrimAtPath("/Rig/Clips/run").GetAttribute("rotations").GetNumTimeSamples() == 10 - SPLIT
    code, _, err = run(capsys, "export", base / "two", "-o", tmp_path / "two.fbx", "-q")
    assert code == 2
    assert one_error_line(err) == (f"nearrigid: error: {tmp_path / 'two.fbx'}: FBX carries one clip here and this "
                                   f"result has 2; export .glb or .usd (one animation per clip)")
    assert not (tmp_path / "two.fbx").exists() and not list(tmp_path.glob("two.fbx*"))
