"""Transfer through a posed source (``correction="posed"``, nearrigid.transfer.posing).

The well-posed case: the source is a character's animation with one pose left out, the target is
the character in that pose. The source's reference, posed onto the target through its own skin,
must land on the target, and the transfer from there must give back the source's frames: the
truth is exact. Analytic on a synthetic quadruped with known parts (rigid and linear-blend
skinned), and measured on Sumner's horse poses (slow).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import SHARED_DATA

from nearrigid.rigidity import bbox_diagonal, fit_rigid_motions
from nearrigid.rotations import closest_rotation
from nearrigid.testing.synthetic import articulated_animation
from nearrigid.transfer.correspondence import identity_correspondence
from nearrigid.transfer.posing import pose_source
from nearrigid.transfer.transfer import transfer

LEFT_OUT = 3


def rms_rigid(X, truth, diag):
    """Per frame: RMS distance after one rigid (Kabsch) alignment, % of ``diag``."""
    a = X - X.mean(axis=1, keepdims=True)
    b = truth - truth.mean(axis=1, keepdims=True)
    R = closest_rotation(np.einsum("tvi,tvj->tji", a, b))
    d = np.einsum("tij,tvj->tvi", R, a) - b
    return 100.0 * np.sqrt((d ** 2).sum(axis=2).mean(axis=1)) / diag


@pytest.fixture(scope="module", params=[0.0, 0.15], ids=["rigid", "blended"])
def case(request):
    anim = articulated_animation("quadruped", n_frames=6, target_faces=2000, blend=request.param, seed=3)
    source = np.delete(anim.frames, LEFT_OUT, axis=0)
    return {"anim": anim, "source": source, "target": anim.frames[LEFT_OUT], "F": anim.faces,
            "labels": anim.face_parts, "diag": bbox_diagonal(anim.frames[0]), "blend": request.param}


def test_posed_reference_recovers_the_pose(case):
    F, labels, target = case["F"], case["labels"], case["target"]
    pose = pose_source(case["source"], F, target, F, identity_correspondence(len(F)), labels, seed=False)
    # Solved from the reference (no seed): the parts' motions are the true ones from frame 0 to
    # the left-out pose, and the skinned reference lands on the target.
    vp = case["anim"].vertex_parts
    R_true, t_true = fit_rigid_motions(case["anim"].frames[[0, LEFT_OUT]], vp)
    tol = 1e-6 if case["blend"] == 0 else 2e-3  # the blend zones: SSDR weights fitted to five frames
    # Blended: the parts' Kabsch fits themselves see the blend zones (measured 0.027 off at most).
    np.testing.assert_allclose(pose.R, R_true[:, 1], atol=1e-5 if case["blend"] == 0 else 0.05)
    np.testing.assert_allclose(pose.V, target, atol=tol * case["diag"])
    assert pose.residual < tol * case["diag"] and pose.seed_frame == 0
    np.testing.assert_allclose(pose.weights.sum(axis=1), 1.0, atol=1e-12)


def test_posed_transfer_gives_back_the_source_frames(case):
    F, labels, source, target = case["F"], case["labels"], case["source"], case["target"]
    out: dict = {}
    X = transfer(source, F, target, F, None, labels, correction="posed", correction_out=out)
    # Measured: 0 (rigid parts), 0.018-0.024 % of the diagonal (blended), in place (no alignment).
    err = 100.0 * np.sqrt(((X - source) ** 2).sum(axis=2).mean(axis=1)) / case["diag"]
    assert err.max() < (1e-4 if case["blend"] == 0 else 0.05), err
    # The Sec. 5 correction on the same case, after a rigid alignment: far from exact.
    smooth = rms_rigid(transfer(source, F, target, F, None, labels, correction="smooth"), source, case["diag"])
    assert rms_rigid(X, source, case["diag"]).max() < 0.1 * smooth.mean()
    assert set(out) >= {"P", "target_labels", "posed_V", "pose_residual", "seed_frame"}
    from nearrigid.validate import compact_labels

    np.testing.assert_array_equal(out["target_labels"], compact_labels(labels))  # numbered as the Sec. 5 ones


@pytest.mark.parametrize("blend", [0.0, 0.15], ids=["rigid", "blended"])
def test_every_pose_left_out_in_turn_is_given_back(blend):
    """Leave one out over the whole synthetic animation: source without pose k, target pose k, exact truth."""
    anim = articulated_animation("quadruped", n_frames=6, target_faces=2000, blend=blend, seed=3)
    F, labels, diag = anim.faces, anim.face_parts, bbox_diagonal(anim.frames[0])
    for k in range(1, len(anim.frames)):
        source = np.delete(anim.frames, k, axis=0)
        X = transfer(source, F, anim.frames[k], F, None, labels, correction="posed")
        err = 100.0 * np.sqrt(((X - source) ** 2).sum(axis=2).mean(axis=1)) / diag
        # Measured, % of the diagonal in place: 0 (rigid); 0.006-0.084 (blended; Sec. 5 smooth 6.9-23.8).
        assert err.max() < (1e-4 if blend == 0 else 0.12), (k, err)


def test_anchored_kabsch_is_the_pulled_least_squares_motion():
    from nearrigid.rotations import closest_rotation as rot
    from nearrigid.transfer.posing import _anchored_kabsch

    rng = np.random.default_rng(7)
    p = rng.normal(size=(40, 3)) * [3.0, 1.0, 0.5]
    w = rng.uniform(0.5, 2.0, size=40)
    R_true, Rn = rot(rng.normal(size=(3, 3))), rot(rng.normal(size=(3, 3)))
    q = p @ R_true.T + [0.3, -1.0, 2.0]
    R, t = _anchored_kabsch(p, q, w, Rn, 0.0)
    np.testing.assert_allclose(R, R_true, atol=1e-9)
    np.testing.assert_allclose(t, [0.3, -1.0, 2.0], atol=1e-9)
    np.testing.assert_allclose(_anchored_kabsch(p, q, w, Rn, 1e9)[0], Rn, atol=1e-6)
    cp = (w @ p) / w.sum()
    spread = float(w @ ((p - cp) ** 2).sum(axis=1))

    def cost(R):  # t at its optimum for R
        tt = (w @ (q - p @ R.T)) / w.sum()
        return float(w @ ((p @ R.T + tt - q) ** 2).sum(axis=1)) + 1.0 * spread * ((R - Rn) ** 2).sum()

    R, _ = _anchored_kabsch(p, q, w, Rn, 1.0)
    assert cost(R) < cost(R_true) and cost(R) < cost(Rn)
    for _ in range(50):  # no nearby rotation does better
        assert cost(R) <= cost(rot(R + 0.05 * rng.normal(size=(3, 3)))) + 1e-12


def test_target_in_the_source_reference_pose_is_a_plain_transfer(case):
    F, labels, source = case["F"], case["labels"], case["source"]
    X = transfer(source, F, source[0], F, None, labels, correction="posed")
    np.testing.assert_allclose(X, source, atol=1e-6 * case["diag"])


def test_pose_source_does_not_mutate_and_checks_inputs(case):
    F, labels, source, target = case["F"], case["labels"], case["source"], case["target"]
    before = source.copy(), target.copy(), labels.copy()
    pose_source(source, F, target, F, identity_correspondence(len(F)), labels, sweeps=1)
    for a, b in zip((source, target, labels), before):
        np.testing.assert_array_equal(a, b)
    import nearrigid

    with pytest.raises(nearrigid.InputError, match="correspondence"):
        pose_source(source, F, target, F, identity_correspondence(len(F))[:-5], labels)
    with pytest.raises(nearrigid.InputError, match="source_labels"):
        pose_source(source, F, target, F, identity_correspondence(len(F)), labels[:-1])


def test_transfer_job_posed_names_frames_and_reports_the_pose(tmp_path, case):
    from pipeline.io.readers import read_animation
    from pipeline.io.writers import write_obj
    from pipeline.transfer_job import transfer_animation

    F, source = case["F"], case["source"]
    src = tmp_path / "walk"
    src.mkdir()
    for t, V in enumerate(source):
        write_obj(src / ("walk-rest.obj" if t == 0 else f"walk-{t:02d}.obj"), V, F)
    write_obj(tmp_path / "quad-03.obj", case["target"], F)
    report = transfer_animation(src, tmp_path / "quad-03.obj", tmp_path / "out", reference=src / "walk-rest.obj",
                                source_labels=case["labels"], correction="posed")
    back = read_animation(tmp_path / "out" / "frames", reference="quad-03_from_walk-rest.obj")
    assert back.frame_names == ["quad-03_from_walk-rest"] + [f"quad-03_from_walk-{t:02d}" for t in range(1, len(source))]
    np.testing.assert_allclose(back.frames, source, atol=3e-3 * case["diag"])  # OBJ text and the blend zones
    assert report["correction"] == "posed" and report["posed_source"]["seed_frame"].startswith("walk-")
    assert report["frame_names"] == back.frame_names


@pytest.mark.slow
def test_horse_pose_left_out_is_transferred_near_exactly():
    """horse-poses without horse-05 -> horse-05: the issue's leave-one-out case for one k."""
    from pipeline.io.readers import read_animation
    from pipeline.run import PipelineParams, segment_animation

    horse = read_animation(SHARED_DATA / "horse-poses")
    k = 5
    keep = [i for i in range(horse.n_frames) if i != k]
    sub = dataclasses.replace(horse, frames=horse.frames[keep], frame_names=[horse.frame_names[i] for i in keep])
    labels = segment_animation(sub, PipelineParams()).labels
    diag = bbox_diagonal(horse.frames[0])
    posed = rms_rigid(transfer(sub.frames, sub.faces, horse.frames[k], sub.faces, None, labels,
                               correction="posed"), sub.frames, diag)
    smooth = rms_rigid(transfer(sub.frames, sub.faces, horse.frames[k], sub.faces, None, labels,
                                correction="smooth"), sub.frames, diag)
    print(f"\nhorse-{k:02d} left out, {labels.max() + 1} parts: posed {posed.mean():.3f} (worst {posed.max():.3f}), "
          f"smooth {smooth.mean():.3f} (worst {smooth.max():.3f})")
    # Measured (22 parts): posed 0.552 % mean, 0.618 % worst frame (0.543 / 0.609 before the normals' pull); Sec. 5
    # smooth 2.310 / 2.776.
    assert posed.mean() < 0.7 and posed.max() < 1.2, posed
    assert posed.mean() < 0.35 * smooth.mean(), (posed, smooth)


def test_auto_goes_through_the_posed_source_only_for_the_same_character(case):
    F, labels, source, target = case["F"], case["labels"], case["source"], case["target"]
    out: dict = {}
    auto = transfer(source, F, target, F, None, labels, correction="auto", correction_out=out)
    assert out["correction"] == "posed"
    np.testing.assert_allclose(auto, transfer(source, F, target, F, None, labels, correction="posed"), atol=1e-12)
    # Other proportions (a thicker body): the posed source cannot land on it, so Sec. 5.
    other = target * np.array([1.0, 1.6, 1.6])
    out = {}
    auto = transfer(source, F, other, F, None, labels, correction="auto", correction_out=out)
    assert out["correction"] == "smooth" and "posed_V" not in out
    np.testing.assert_allclose(auto, transfer(source, F, other, F, None, labels, correction="smooth"), atol=1e-12)
