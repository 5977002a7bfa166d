"""The ``nearrigid`` command line, run in-process through ``pipeline.cli.main`` (one real subprocess)."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.errors import InputError
from pipeline.io.outputs import REQUIRED_FILES, load_results
from pipeline.io.writers import write_animation

ROOT = Path(__file__).resolve().parents[1]

# An octahedron: 6 vertices, 8 triangles; enough for every bad-input case (they fail while reading).
OCT_V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=float)
OCT_F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])


def obj_text(V, F, quad=False) -> str:
    text = "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in np.asarray(V, dtype=float).tolist())
    faces = [[a + 1, b + 1, c + 1] for a, b, c in np.asarray(F).tolist()]
    if quad:  # the first face gets a fourth corner
        faces[0].append(4)
    return text + "".join("f " + " ".join(map(str, f)) + "\n" for f in faces)


def oct_folder(folder: Path, n_frames: int = 3) -> Path:
    folder.mkdir(parents=True)
    for t in range(n_frames):
        (folder / f"{t:04d}.obj").write_text(obj_text(OCT_V * (1 + 0.1 * t), OCT_F))
    return folder


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".tmp-" in p.name or ".old-" in p.name)


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def synthetic():
    from nearrigid.testing.synthetic import articulated_animation

    return articulated_animation("quadruped", n_frames=8)  # 980 vertices, 1956 faces


@pytest.fixture(scope="module")
def anim_npz(synthetic, tmp_path_factory) -> Path:
    return write_animation(tmp_path_factory.mktemp("npz") / "quadruped.npz", synthetic.frames, synthetic.faces,
                           fmt="npz")[0]


# ------------------------------------------------------------------------------ help


def test_help_in_a_real_process():
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "--help"], cwd=ROOT, capture_output=True,
                          text=True, timeout=60, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr
    assert "examples:" in proc.stdout and "segment" in proc.stdout and "info" in proc.stdout
    assert proc.stderr == ""


@pytest.mark.parametrize("command, option", [("segment", "--target-faces"), ("info", "--json")])
def test_subcommand_help_has_examples(capsys, command, option):
    code, out, _ = run(capsys, command, "--help")
    assert code == 0
    assert "examples:" in out and f"nearrigid {command} " in out and option in out


@pytest.mark.parametrize("command", ["segment", "batch"])
def test_help_reads_the_defaults_from_the_parameter_fields(capsys, monkeypatch, command):
    import dataclasses

    from nearrigid import SegmentParams
    from nearrigid.refinement.params import RefineParams
    from pipeline.params import PipelineParams

    code, out, _ = run(capsys, command, "--help")
    text = " ".join(out.split())
    assert code == 0 and "{default:" not in text
    seg, rp = SegmentParams(), RefineParams()
    assert f"(default {PipelineParams().target_faces})" in text and f"(default {rp.lam})" in text
    for k in ("delta", "epsilon", "gamma", "alpha", "stop_area"):
        assert f"(default {getattr(seg, k)})" in text, k
    # The field is what --help reads: change its default and the help text follows.
    (lam,) = [f for f in dataclasses.fields(RefineParams) if f.name == "lam"]
    monkeypatch.setattr(lam, "default", 0.01234)
    code, out, _ = run(capsys, command, "--help")
    assert "(default 0.01234)" in " ".join(out.split())


def test_no_command_and_unknown_option_are_usage_errors(capsys):
    assert run(capsys, )[0] == 2
    code, _, err = run(capsys, "segment", "x.npz", "-o", "o", "--frobnicate")
    assert code == 2 and "unrecognized arguments" in err
    code, _, err = run(capsys, "segment", "x.npz", "-o", "o", "--target-faces", "0")
    assert code == 2 and "positive integer" in err


# ------------------------------------------------------------------------------ segment


def test_segment_npz_writes_every_output(capsys, anim_npz, synthetic, tmp_path):
    out = tmp_path / "out"
    code, stdout, stderr = run(capsys, "segment", anim_npz, "-o", out)
    assert code == 0, stderr
    for name in REQUIRED_FILES:
        assert (out / name).is_file(), name
    assert leftovers(tmp_path) == []
    res = load_results(out)
    m = len(synthetic.faces)
    assert res.labels.shape == (m,) and res.labels.dtype == np.int64
    assert res.labels.min() == 0 and set(np.unique(res.labels)) == set(range(res.n_parts))
    rep = res.report
    for key in ("input", "parameters", "n_parts", "parts", "rigidity_error", "timings", "versions", "machine"):
        assert key in rep, key
    assert rep["input"]["faces"] == m and rep["n_parts"] == res.n_parts == len(rep["parts"])
    assert rep["command"][:2] == ["nearrigid", "segment"]
    for stage in ("read", "segment", "rigid_fits", "write", "total"):
        assert rep["timings"][stage] >= 0, stage
    # The summary on stdout; stage lines and the final bar of reading on stderr.
    assert f"{res.n_parts} near-rigid parts" in stdout and f"results in {out}/" in stdout
    assert "reading frames" in stderr and "8/8" in stderr and "Traceback" not in stderr


def test_existing_outdir_refused_without_force(capsys, anim_npz, tmp_path):
    out = tmp_path / "out"
    assert run(capsys, "segment", anim_npz, "-o", out, "-q")[0] == 0
    before = (out / "report.json").read_bytes()
    code, stdout, stderr = run(capsys, "segment", anim_npz, "-o", out, "-q")
    assert code == 2 and stdout == ""
    assert stderr.count("\n") == 1 and stderr.startswith(f"nearrigid: error: {out}: ") and "--force" in stderr
    assert (out / "report.json").read_bytes() == before
    code, stdout, stderr = run(capsys, "segment", anim_npz, "-o", out, "--force", "--quiet")
    assert code == 0 and stdout == "" and stderr == ""
    assert json.loads((out / "report.json").read_text())["command"][-2:] == ["--force", "--quiet"]
    assert leftovers(tmp_path) == []


def test_parameters_reach_the_report(capsys, anim_npz, tmp_path):
    out = tmp_path / "out"
    code, _, err = run(capsys, "segment", anim_npz, "-o", out, "-q", "--part-meshes", "--delta", "0.2", "--epsilon", "1.5",
                       "--gamma", "0.3", "--alpha", "0.4", "--stop-area", "0.01", "--target-faces", "1500",
                       "--no-refine")
    assert code == 0, err
    p = json.loads((out / "report.json").read_text())["parameters"]
    assert (p["target_faces"], p["simplify"], p["refine"]) == (1500, True, False)
    seg = p["segment"]
    assert (seg["delta"], seg["epsilon"], seg["gamma"], seg["alpha"], seg["stop_area"]) == (0.2, 1.5, 0.3, 0.4, 0.01)
    res = load_results(out)
    assert res.coarse is not None and len(res.coarse.faces) <= 1500 and not res.D_computed
    assert len(res.parts) == res.n_parts


def test_bad_parameter_is_one_line(capsys, anim_npz, tmp_path):
    code, _, err = run(capsys, "segment", anim_npz, "-o", tmp_path / "out", "-q", "--delta", "2")
    assert code == 2 and err.count("\n") == 1 and "delta=2.0" in err
    assert not (tmp_path / "out").exists()


def _vertex_count(folder: Path) -> Path:
    oct_folder(folder)
    V = np.vstack([OCT_V, [[0.0, 0.0, 2.0]]])
    (folder / "0002.obj").write_text(obj_text(V, OCT_F))
    return folder / "0002.obj"


def _truncated(folder: Path) -> Path:
    oct_folder(folder)
    text = (folder / "0001.obj").read_text()
    cut = text.rindex("f ") + 4  # "f 8 " : the last face cut off after its first corner
    (folder / "0001.obj").write_text(text[:cut])
    return folder / "0001.obj"


def _empty(folder: Path) -> Path:
    folder.mkdir()
    return folder


def _nan(folder: Path) -> Path:
    oct_folder(folder)
    V = OCT_V.copy()
    V[3, 1] = np.nan
    (folder / "0002.obj").write_text(obj_text(V, OCT_F))
    return folder / "0002.obj"


def _quad(folder: Path) -> Path:
    oct_folder(folder)
    (folder / "0000.obj").write_text(obj_text(OCT_V, OCT_F, quad=True))
    return folder / "0000.obj"


BAD_INPUTS = {
    "different vertex count": (_vertex_count, "vertices"),
    "truncated obj": (_truncated, "cut off"),
    "empty folder": (_empty, "empty"),
    "nan coordinate": (_nan, "NaN"),
    "quad face": (_quad, "only triangles"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_is_one_line_naming_the_file_and_leaves_no_outdir(capsys, tmp_path, case):
    make, problem = BAD_INPUTS[case]
    bad = make(tmp_path / "frames")
    out = tmp_path / "out"
    code, stdout, stderr = run(capsys, "segment", tmp_path / "frames", "-o", out, "--quiet")
    assert code == 2 and stdout == ""
    assert stderr.count("\n") == 1 and stderr.startswith("nearrigid: error: "), stderr
    assert str(bad) in stderr and problem in stderr
    assert "Traceback" not in stderr
    assert not out.exists() and leftovers(tmp_path) == []
    # Without --quiet the stage lines come first; the error is still the last, single line.
    code, _, stderr = run(capsys, "segment", tmp_path / "frames", "-o", out)
    assert code == 2 and "Traceback" not in stderr
    assert stderr.splitlines()[-1].startswith(f"nearrigid: error: {bad}")
    assert not out.exists()


def test_debug_shows_the_exception(tmp_path):
    _nan(tmp_path / "frames")
    with pytest.raises(InputError, match="NaN"):
        main(["segment", str(tmp_path / "frames"), "-o", str(tmp_path / "out"), "-q", "--debug"])
    with pytest.raises(InputError, match="NaN"):
        main(["--debug", "segment", str(tmp_path / "frames"), "-o", str(tmp_path / "out"), "-q"])
    assert not (tmp_path / "out").exists()


def test_internal_error_exit_1(capsys, anim_npz, tmp_path, monkeypatch):
    import pipeline.run

    def broken(*a, **k):
        raise RuntimeError("boom\nsecond line")

    monkeypatch.setattr(pipeline.run, "segment_animation", broken)
    code, _, err = run(capsys, "segment", anim_npz, "-o", tmp_path / "out", "-q")
    assert code == 1 and err.count("\n") == 1
    assert "internal error: RuntimeError: boom second line" in err and "--debug" in err
    assert not (tmp_path / "out").exists()


def test_outdir_that_is_the_input_is_refused(capsys, tmp_path):
    folder = oct_folder(tmp_path / "frames")
    before = sorted(p.name for p in folder.iterdir())
    code, _, err = run(capsys, "segment", folder, "-o", folder, "-q", "--force")
    assert code == 2 and "is the input itself" in err
    assert sorted(p.name for p in folder.iterdir()) == before


def test_obj_folder_with_reference_leaves_inputs_untouched(capsys, synthetic, tmp_path):
    folder = tmp_path / "frames"
    names = [f"pose{t}" for t in range(synthetic.frames.shape[0])]
    write_animation(folder, synthetic.frames, synthetic.faces, names=names)

    def snapshot():
        files = {p.name: (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns) for p in folder.iterdir()}
        return files, folder.stat().st_mtime_ns

    before = snapshot()
    out = tmp_path / "out"
    code, _, err = run(capsys, "segment", folder, "--reference", folder / "pose3.obj", "-o", out, "-q")
    assert code == 0, err
    assert snapshot() == before
    rep = json.loads((out / "report.json").read_text())
    assert rep["input"]["frame_names"][0] == "pose3" and len(rep["input"]["frame_names"]) == len(names)
    V = load_results(out).reference
    np.testing.assert_allclose(V, synthetic.frames[3], rtol=0, atol=1e-5)


# ------------------------------------------------------------------------------ info


def test_info_prints_the_counts(capsys, tmp_path):
    folder = oct_folder(tmp_path / "frames")
    code, out, err = run(capsys, "info", folder, "-q")
    assert code == 0 and err == ""
    assert "3 frames, 6 vertices, 8 faces, 12 edges" in out
    assert "components: 1" in out and "non-manifold edges: 0" in out and "degenerate faces: 0" in out
    assert "bbox: [-1, -1, -1] .. [1, 1, 1]" in out
    code, out, _ = run(capsys, "info", folder / "0000.obj", "--json")
    info = json.loads(out)
    assert code == 0 and (info["frames"], info["vertices"], info["faces"]) == (1, 6, 8)
    assert info["watertight"] is True and info["bbox_diagonal"] == pytest.approx(2 * np.sqrt(3))


def test_info_bad_input(capsys, tmp_path):
    bad = _quad(tmp_path / "frames")
    code, out, err = run(capsys, "info", tmp_path / "frames", "-q")
    assert code == 2 and out == "" and err.count("\n") == 1 and str(bad) in err
