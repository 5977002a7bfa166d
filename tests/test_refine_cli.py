"""`segment --method / --parts / --max-error` end to end: coarse-to-fine quality, exact counts, bad input."""

import json
from pathlib import Path

import numpy as np
import pytest

import nearrigid
from pipeline.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _run(capsys, *argv):
    code = main([str(x) for x in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("which", ["bundled", "generated"])
def test_defaults_find_the_known_parts_coarse_to_fine(capsys, tmp_path, creature, which):
    if which == "bundled":
        path, truth, extra = ROOT / "data" / "default.npz", np.load(ROOT / "data" / "default.npz")["face_parts"], []
    else:
        path, truth, extra = creature[0], creature[1].face_parts, ["--target-faces", "2000"]
    out = tmp_path / "out"
    code, _, err = _run(capsys, "segment", path, "-o", out, "-q", *extra)
    assert code == 0, err
    labels = np.load(out / "labels.npy")
    report = json.loads((out / "report.json").read_text())
    assert report["coarse"] is not None  # the coarse-to-fine path ran
    assert nearrigid.adjusted_rand_index(labels, truth) >= 0.95
    assert report["part_count"]["history"] and report["part_count"]["final"]["parts"] == labels.max() + 1


def test_parts_gives_exactly_k_connected_parts(capsys, tmp_path, creature):
    path, a = creature
    out = tmp_path / "out"
    code, _, err = _run(capsys, "segment", path, "-o", out, "-q", "--parts", "7", "--target-faces", "2000", "--render")
    assert code == 0, err
    labels = np.load(out / "labels.npy")
    g = nearrigid.dual_graph(a.frames[0], a.faces)
    n_pieces, _ = g.label_components(labels)
    assert labels.max() + 1 == 7 and n_pieces == 7
    report = json.loads((out / "report.json").read_text())
    assert report["parameters"]["parts"] == 7 and report["parameters"]["method"] == "refined"
    assert report["part_count"]["history"][-1]["parts"] == 7
    assert (out / "sheet.png").is_file()


def test_method_paper_skips_the_refinement(capsys, tmp_path, creature):
    path, a = creature
    outs = {}
    for method in ("paper", "refined"):
        out = tmp_path / method
        code, _, err = _run(capsys, "segment", path, "-o", out, "-q", "--method", method, "--target-faces", "2000")
        assert code == 0, err
        outs[method] = json.loads((out / "report.json").read_text())
    assert outs["paper"]["part_count"]["history"] == []
    assert "rigid_refinement" not in outs["paper"]["timings"]
    assert outs["refined"]["rigidity_error"] < outs["paper"]["rigidity_error"]


@pytest.mark.parametrize("args, option", [
    (["--parts", "0"], "--parts"),
    (["--parts", "-3"], "--parts"),
    (["--max-error", "-1"], "--max-error"),
    (["--max-error", "nan"], "--max-error"),
    (["--parts", "4", "--max-error", "2"], "--max-error"),
    (["--parts", "99999999"], "--parts"),
])
def test_bad_part_options_exit_2_naming_the_option(capsys, tmp_path, creature, args, option):
    out = tmp_path / "out"
    code, _, err = _run(capsys, "segment", creature[0], "-o", out, "-q", *args)
    assert code == 2
    last = err.strip().splitlines()[-1]
    assert option in last and "Traceback" not in err
    assert not out.exists()


def test_unreachable_part_count_names_the_nearest(capsys, tmp_path):
    a = nearrigid.two_bone_bend(n_frames=4, target_faces=600)
    n = a.frames.shape[1]
    path = tmp_path / "two.npz"
    np.savez(path, frames=np.concatenate([a.frames, a.frames + [4.0, 0, 0]], axis=1),
             faces=np.concatenate([a.faces, a.faces + n]))
    out = tmp_path / "out"
    code, _, err = _run(capsys, "segment", path, "-o", out, "-q", "--parts", "1")
    assert code == 2
    last = err.strip().splitlines()[-1]
    assert last.startswith("nearrigid: error: --parts:") and "nearest reachable: 2" in last
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_batch_takes_the_part_options(capsys, tmp_path, creature):
    out = tmp_path / "batch"
    code, _, err = _run(capsys, "batch", creature[0], "-o", out, "-j", "0", "--parts", "5", "--target-faces", "2000",
                        "--part-meshes")
    assert code == 0, err
    (item,) = [p for p in out.iterdir() if p.is_dir()]
    labels = np.load(item / "labels.npy")
    assert labels.max() + 1 == 5
    assert len(list((item / "parts").glob("part_*.ply"))) == 5


def test_batch_method_paper_and_a_bad_manifest_method(capsys, tmp_path, creature):
    out = tmp_path / "batch"
    code, _, err = _run(capsys, "batch", creature[0], "-o", out, "-j", "0", "--method", "paper", "--target-faces", "2000")
    assert code == 0, err
    (item,) = [p for p in out.iterdir() if p.is_dir()]
    report = json.loads((item / "report.json").read_text())
    assert report["parameters"]["method"] == "paper" and report["part_count"]["history"] == []
    man = tmp_path / "batch.toml"
    man.write_text(f'[[item]]\ninput = "{creature[0]}"\nmethod = "best"\n')
    code, _, err = _run(capsys, "batch", "--manifest", man, "-o", tmp_path / "bad", "-j", "0")
    assert code == 2 and "method" in err.strip().splitlines()[-1]
