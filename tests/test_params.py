"""PipelineParams: one record with the refinement's parameters, each value checked in one place and settable everywhere."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nearrigid.refinement.params import RefineParams
from nearrigid.testing.synthetic import articulated_animation
from pipeline.batch.items import make_params
from pipeline.cli import main
from pipeline.errors import InputError
from pipeline.io.writers import write_animation
from pipeline.params import ParameterError, PipelineParams
from pipeline.run import segment_animation


@pytest.mark.parametrize("kw, field", [
    ({"parts": 0}, "parts"), ({"parts": 2.5}, "parts"), ({"max_error": -1.0}, "max_error"),
    ({"max_error": float("nan")}, "max_error"), ({"target_faces": 0}, "target_faces"), ({"method": "fast"}, "method"),
    ({"fine_band": float("inf")}, "fine_band"), ({"parts_band_factor": 0.5}, "parts_band_factor"),
    ({"parts": 3, "method": "paper"}, "parts"), ({"parts": 3, "max_error": 2.0}, "max_error"),
])
def test_a_refused_value_names_its_field(kw, field):
    with pytest.raises(ParameterError) as info:
        PipelineParams(**kw)
    assert info.value.name == field and str(info.value).startswith(f"{field}: ")


@pytest.mark.parametrize("argv, option", [
    (["--parts", "0"], "--parts"), (["--max-error", "-2"], "--max-error"), (["--target-faces", "0"], "--target-faces"),
    (["--lambda", "-1"], "--lambda"),
])
def test_the_cli_reports_a_refused_value_under_its_option(capsys, tmp_path, argv, option):
    code = main(["segment", str(tmp_path / "x.npz"), "-o", str(tmp_path / "o"), *argv])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith(f"nearrigid: error: {option}: "), err


def test_manifest_values_reach_the_refinement():
    params, _ = make_params({"lam": 0.05, "max-sweeps": 2, "gamma": 0.2, "parts_band_factor": 3.0})
    assert params.refinement == RefineParams(lam=0.05, max_sweeps=2)
    assert params.segment.gamma == 0.2 and params.parts_band_factor == 3.0
    with pytest.raises(InputError, match="lam"):
        make_params({"lam": -1.0}, where="batch.toml [item 1]")
    with pytest.raises(InputError, match="max_sweeps = 1.5: expected int"):
        make_params({"max_sweeps": 1.5})


def test_lambda_is_used_and_recorded(tmp_path, capsys):
    """A much larger λ makes cuts dearer: the boundary on the original mesh gets no longer, the report says which λ."""
    s = articulated_animation("quadruped", n_frames=6, target_faces=1500, seed=4)
    path = tmp_path / "q.npz"
    write_animation(path, s.frames, s.faces, fmt="npz")
    assert main(["segment", str(path), "-o", str(tmp_path / "big"), "-q", "--lambda", "2.0", "--target-faces", "800"]) == 0
    report = json.loads((tmp_path / "big" / "report.json").read_text())
    assert report["parameters"]["refinement"]["lam"] == 2.0
    from pipeline.animation import Animation

    anim = Animation(frames=s.frames, faces=s.faces)
    base = segment_animation(anim, PipelineParams(target_faces=800))
    big = np.load(tmp_path / "big" / "labels.npy")
    small_lam = segment_animation(anim, PipelineParams(target_faces=800, refinement=RefineParams(lam=0.0)))
    assert not np.array_equal(small_lam.labels, big)

    def cut_length(labels):
        i, j = base.pairs.T
        return np.count_nonzero(labels[i] != labels[j])

    assert cut_length(big) < cut_length(small_lam.labels)
