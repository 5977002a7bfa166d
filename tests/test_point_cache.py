"""``nearrigid transfer ... --cache F.abc|.usdc``: the transferred animation as a time-sampled point cache."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from nearrigid.testing.synthetic import articulated_animation
from pipeline.io.readers import read_animation
from pipeline.io.writers import write_obj
from pipeline.qa.blender_play import aligned_error, blender_playback, rest_alignment
from helpers import one_error_line, run


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    anim = articulated_animation("chain", n_frames=6, target_faces=800)
    base = tmp_path_factory.mktemp("cache")
    src = base / "src.npz"
    np.savez(src, frames=anim.frames, faces=anim.faces)
    target = base / "target.obj"
    write_obj(target, anim.frames[0] * np.array([1.0, 1.5, 1.5]), anim.faces)
    return src, target


def alembic_samples(path):
    """Every sample of the file's one OPolyMesh: positions ``(T, n, 3)``, faces as written, seconds per sample."""
    import alembic3d as abc

    top = abc.Abc.IArchive(str(path)).getTop()
    assert top.getNumChildren() == 1
    schema = abc.AbcGeom.IPolyMesh(top, top.getChild(0).getName()).getSchema()
    T = schema.getNumSamples()
    ts = schema.getTimeSampling()  # (ISampleSelector(int) is taken as a time in seconds by the bindings)
    P = np.array([np.array(schema.getValue(abc.Abc.ISampleSelector(ts.getSampleTime(k))).getPositions()) for k in range(T)])
    faces = np.array(schema.getValue().getFaceIndices()).reshape(-1, 3)
    return P, faces, schema.getTimeSampling().getTimeSamplingType().getTimePerCycle()


@pytest.mark.parametrize("suffix", [".abc", ".usdc"])
def test_transfer_writes_a_point_cache_with_one_sample_per_frame(chain, tmp_path, capsys, suffix):
    src, target = chain
    out, cache = tmp_path / "out", tmp_path / "caches" / f"camel{suffix}"
    code, _, err = run(capsys, "transfer", src, "--target", target, "-o", out, "--cache", cache, "--fps", 24, "-q")
    assert code == 0, err
    produced = read_animation(out / "transferred.npz")
    X, F = produced.frames, produced.faces
    assert json.loads((out / "report.json").read_text())["files"]["point_cache"] == str(cache)
    if suffix == ".abc":
        P, faces, per_sample = alembic_samples(cache)
        np.testing.assert_array_equal(faces, F[:, ::-1])  # Alembic's clockwise winding
        assert per_sample == pytest.approx(1 / 24)
    else:
        from pxr import Usd, UsdGeom

        stage = Usd.Stage.Open(str(cache))
        mesh = UsdGeom.Mesh(stage.GetDefaultPrim())
        assert list(mesh.GetPointsAttr().GetTimeSamples()) == list(range(len(X)))
        P = np.array([np.array(mesh.GetPointsAttr().Get(t)) for t in range(len(X))])
        np.testing.assert_array_equal(np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3), F)
        assert stage.GetTimeCodesPerSecond() == 24 and UsdGeom.GetStageUpAxis(stage) == "Y"
    assert P.shape == X.shape
    np.testing.assert_allclose(P, X, rtol=0, atol=1e-6 * np.ptp(X))  # float32
    assert not [p for p in tmp_path.rglob("*.tmp-*")]


def test_blender_opens_the_alembic_cache_with_every_frame(chain, tmp_path, capsys):
    src, target = chain
    cache = tmp_path / "camel.abc"
    code, _, err = run(capsys, "transfer", src, "--target", target, "-o", tmp_path / "out", "--cache", cache, "-q")
    assert code == 0, err
    X = read_animation(tmp_path / "out" / "transferred.npz").frames
    played = blender_playback(cache, 30, tmp_path)
    assert played["frames"].shape == X.shape  # one sample per frame, every vertex
    # Blender reads Alembic's +Y up into its +Z up: (x, y, z) -> (x, -z, y).
    np.testing.assert_allclose(rest_alignment(played["rest"], X[0]), [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-6)
    assert aligned_error(played["rest"], played["frames"], X) < 1e-3  # the positions, to float32


def test_bad_or_unwritable_cache_is_refused_before_any_work(chain, tmp_path, capsys, monkeypatch):
    src, target = chain
    out = tmp_path / "out"
    for cache, needle in [(tmp_path / "a.txt", ".abc"), (tmp_path, "folder")]:
        code, _, err = run(capsys, "transfer", src, "--target", target, "-o", out, "--cache", cache)
        assert code == 2 and needle in one_error_line(err) and not out.exists()
    code, _, err = run(capsys, "transfer", src, "--target", target, "-o", out, "--cache", tmp_path / "a.abc", "--fps", 0)
    assert code == 2 and "--fps" in one_error_line(err) and not out.exists()
    monkeypatch.setitem(sys.modules, "alembic3d", None)
    code, _, err = run(capsys, "transfer", src, "--target", target, "-o", out, "--cache", tmp_path / "a.abc")
    assert code == 2 and "pip install 'nearrigid[alembic]'" in one_error_line(err)
    assert not out.exists() and not (tmp_path / "a.abc").exists()
