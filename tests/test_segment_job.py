"""The segment job (read -> segment -> write as one unit) and the one error classifier the CLI and batch share."""

from __future__ import annotations

import errno
import json

import numpy as np
import pytest

import nearrigid
from nearrigid.testing.synthetic import articulated_animation
from pipeline.batch.task import ItemTask, run_item
from pipeline.cli import main
from pipeline.coarse import SimplificationError
from pipeline.errors import InputError
from pipeline.io.writers import write_animation
from pipeline.params import ParameterError, PipelineParams
from pipeline.segment_job import SegmentJob, classify_error, run_segment_job


def test_the_classifier_tells_input_environment_and_internal_apart(tmp_path):
    full = OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "out" / "labels.npy"))
    assert classify_error(full) == ("environment", f"{tmp_path / 'out' / 'labels.npy'}: No space left on device")
    denied = PermissionError(errno.EACCES, "Permission denied", "/root/x", None, "/root/y")
    assert classify_error(denied) == ("environment", "/root/x -> /root/y: Permission denied")
    missing = FileNotFoundError(errno.ENOENT, "No such file or directory", "a.obj")
    assert classify_error(missing) == ("input", "a.obj: No such file or directory")
    assert classify_error(InputError("a.obj", "line 3:\n bad")) == ("input", "a.obj: line 3: bad")
    assert classify_error(nearrigid.InputError("faces: bad"), "a.npz") == ("input", "a.npz: faces: bad")
    assert classify_error(nearrigid.InputError("a.npz: faces: bad"), "a.npz") == ("input", "a.npz: faces: bad")
    assert classify_error(SimplificationError("no faces"), "a.npz") == ("input", "a.npz: simplification failed: no faces")
    assert classify_error(ParameterError("parts", "expected a positive number of parts, got 0"))[0] == "input"
    assert classify_error(MemoryError()) == ("internal", "out of memory")
    assert classify_error(ZeroDivisionError("x\ny")) == ("internal", "ZeroDivisionError: x y")


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    s = articulated_animation("chain", n_frames=5, target_faces=800, seed=2, n_bones=3)
    path = tmp_path_factory.mktemp("job") / "chain.npz"
    write_animation(path, s.frames, s.faces, fmt="npz")
    return path


def test_the_job_writes_what_the_cli_writes(small, tmp_path, capsys):
    params = PipelineParams(target_faces=500)
    done = run_segment_job(SegmentJob(inputs=(str(small),), reference=None, params=params, outdir=str(tmp_path / "job")))
    assert main(["segment", str(small), "-o", str(tmp_path / "cli"), "-q", "--target-faces", "500"]) == 0
    np.testing.assert_array_equal(np.load(tmp_path / "job" / "labels.npy"), np.load(tmp_path / "cli" / "labels.npy"))
    np.testing.assert_array_equal(done.result.labels, np.load(tmp_path / "cli" / "labels.npy"))
    report = json.loads((tmp_path / "job" / "report.json").read_text())
    assert report["parameters"]["refinement"] == {
        "lam": params.refinement.lam, "deformation_weight": params.refinement.deformation_weight,
        "reach": params.refinement.reach, "max_iterations": params.refinement.max_iterations,
        "max_sweeps": params.refinement.max_sweeps, "part_cost": params.refinement.part_cost}
    assert report["parameters"]["parts_band_factor"] == params.parts_band_factor


def test_cli_and_batch_name_the_same_unreachable_part_count(small, tmp_path, capsys):
    code = main(["segment", str(small), "-o", str(tmp_path / "cli"), "-q", "--parts", "200"])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 2 and err.startswith("nearrigid: error: --parts:"), err
    task = ItemTask(name="chain", inputs=(str(small),), reference=None, params=PipelineParams(parts=200),
                    part_meshes=False, outdir=str(tmp_path / "batch"), batch={})
    out = run_item(task)
    assert out["status"] == "failed" and out["error_kind"] == "input"
    assert "nearrigid: error: " + out["error"] == err
    assert not (tmp_path / "batch").exists() and not (tmp_path / "cli").exists()


def test_a_full_disk_is_the_environment_named_by_path(small, tmp_path, monkeypatch):
    from pipeline.io import writers

    def full(path, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(writers, "write_npy", full)
    monkeypatch.setattr("pipeline.io.outputs.write_npy", full)
    task = ItemTask(name="chain", inputs=(str(small),), reference=None, params=PipelineParams(target_faces=500),
                    part_meshes=False, outdir=str(tmp_path / "batch"), batch={})
    out = run_item(task)
    assert out["error_kind"] == "environment" and out["error"].endswith("labels.npy: No space left on device"), out
    assert not (tmp_path / "batch").exists()
