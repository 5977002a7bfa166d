"""Horse -> camel deformation transfer on Sumner's data (../shared/data), plain and Sec. 5.

``camel-poses/camel-NN.obj`` were made by Sumner by transferring ``horse-poses/horse-NN.obj`` onto
``camel-reference.obj``, so they are the expected output. Errors are mean vertex distances after
removing the translation (which transfer leaves free), in % of the camel's bounding-box diagonal.
The marker correspondence (~20 s) is computed once per session into a temporary cache.
"""

from __future__ import annotations


import numpy as np
import pytest

from helpers import SHARED_DATA

from nearrigid.paper.segment import segment
from nearrigid.transfer.transfer import transfer
from pipeline.io.readers import read_animation, read_mesh
from pipeline.transfer_job import cached_marker_correspondence, read_markers, transfer_animation

DATA = SHARED_DATA
MARKERS = DATA / "horse-camel-markers" / "horse_camel.cons"
POSED_TARGET = 5  # camel-05.obj as the target's reference pose in (b)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def horse():
    return read_animation(DATA / "horse-poses")


@pytest.fixture(scope="module")
def camel():
    anim = read_animation(DATA / "camel-poses")
    assert anim.frame_names[0] == "camel-reference" and anim.n_frames == 11
    return anim


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("correspondence-cache")


@pytest.fixture(scope="module")
def correspondence(horse, camel, cache):
    C, info = cached_marker_correspondence(horse.frames[0], horse.faces, camel.frames[0], camel.faces,
                                           read_markers(MARKERS), cache_dir=cache)
    assert not info["cached"]
    return C


@pytest.fixture(scope="module")
def horse_labels(horse):
    # The paper's Sec. 5 with the paper's parts (the figures below were measured with them; the
    # refined default's parts give smooth 5.20 %, ratio 0.468 against plain).
    return segment(horse.frames, horse.faces, method="paper").labels


def errors(X, truth, diag):
    d = (X - X.mean(axis=1, keepdims=True)) - (truth - truth.mean(axis=1, keepdims=True))
    return 100.0 * np.linalg.norm(d, axis=2).mean(axis=1) / diag


def diagonal(V):
    return float(np.linalg.norm(np.ptp(V, axis=0)))


def test_correspondence_covers_both_meshes_and_is_cached(horse, camel, correspondence, cache):
    C = correspondence
    np.testing.assert_array_equal(np.unique(C[:, 1]), np.arange(camel.n_faces))
    assert np.unique(C[:, 0]).size == horse.n_faces
    again, info = cached_marker_correspondence(horse.frames[0], horse.faces, camel.frames[0], camel.faces,
                                               read_markers(MARKERS), cache_dir=cache)
    assert info["cached"] and info["seconds"] < 2.0
    np.testing.assert_array_equal(again, C)


def test_plain_transfer_reproduces_sumners_camel_poses(horse, camel, correspondence):
    X = transfer(horse.frames, horse.faces, camel.frames[0], camel.faces, correspondence)
    diag = diagonal(camel.frames[0])
    err = errors(X[1:], camel.frames[1:], diag)
    untouched = errors(np.broadcast_to(camel.frames[0], camel.frames[1:].shape), camel.frames[1:], diag)
    print("\n(a) plain onto camel-reference, % of diagonal per pose:", np.round(err, 2), "mean", round(err.mean(), 3))
    # Measured: 1.10-2.30 %, mean 1.546 %, while the poses are 6.6-23 % away from the reference.
    assert err.max() < 2.35, err
    assert err.mean() < 1.56, err
    assert np.all(err < 0.25 * untouched), (err, untouched)
    # Frame 0 is the source reference: the target comes back unchanged.
    np.testing.assert_allclose(X[0], camel.frames[0], atol=1e-7)


def test_variant_pose_correction_on_a_posed_camel(horse, camel, correspondence, horse_labels):
    target = camel.frames[POSED_TARGET]
    diag = diagonal(camel.frames[0])
    plain = errors(transfer(horse.frames, horse.faces, target, camel.faces, correspondence)[1:],
                   camel.frames[1:], diag)
    fixed = errors(transfer(horse.frames, horse.faces, target, camel.faces, correspondence,
                            source_labels=horse_labels)[1:], camel.frames[1:], diag)
    parts = errors(transfer(horse.frames, horse.faces, target, camel.faces, correspondence,
                            source_labels=horse_labels, correction="parts")[1:], camel.frames[1:], diag)
    print(f"\n(b) onto camel-{POSED_TARGET:02d}, {horse_labels.max() + 1} parts; plain:", np.round(plain, 2),
          "mean", round(plain.mean(), 3), "\n    corrected:", np.round(fixed, 2), "mean", round(fixed.mean(), 3),
          "ratio", round(fixed.mean() / plain.mean(), 3), "\n    per part:", np.round(parts, 2), "mean",
          round(parts.mean(), 3))
    assert plain.mean() > 2.0 * 2.0  # the posed reference really breaks plain transfer
    # Measured with the 26 parts of nearrigid.segment: plain 11.11 %, smooth 5.03 %, parts 5.02 %
    # (5.08 % before seam faces were down-weighted in the rotation fit). What is left is mostly
    # the camel's own rest stance, which Eq. 9 replaces by the horse's (scripts/bench_transfer).
    assert fixed.mean() <= 0.46 * plain.mean(), (fixed.mean(), plain.mean())
    assert fixed.mean() < 5.1 and parts.mean() < 5.1, (fixed.mean(), parts.mean())


def test_transfer_job_end_to_end(tmp_path, horse, camel, cache, correspondence, horse_labels):
    out = tmp_path / "out"
    report = transfer_animation(DATA / "horse-poses", DATA / "camel-poses" / f"camel-{POSED_TARGET:02d}.obj", out,
                                markers=MARKERS, correspondence_mesh=DATA / "camel-poses" / "camel-reference.obj",
                                source_labels=horse_labels, cache_dir=cache)
    assert report["correspondence"]["cached"]  # same meshes and markers as the fixture
    back = read_animation(out / "frames", reference=f"camel-{POSED_TARGET:02d}_from_horse-reference.obj")
    assert back.frame_names == [f"camel-{POSED_TARGET:02d}_from_{name}" for name in horse.frame_names]
    np.testing.assert_array_equal(back.faces, camel.faces)
    expected = transfer(horse.frames, horse.faces, camel.frames[POSED_TARGET], camel.faces, correspondence,
                        source_labels=horse_labels)
    np.testing.assert_allclose(back.frames, expected, atol=1e-5)  # OBJ text keeps ~7 digits
    labels = np.load(out / "labels.npy")
    assert labels.shape == (camel.n_faces,) and labels.dtype == np.int64
    assert set(np.unique(labels)) <= set(np.unique(horse_labels))
    V, F = read_mesh(out / "parts.ply")
    np.testing.assert_array_equal(F, camel.faces)
    assert report["timings"]["transfer"]["factor"] > 0 and len(report["part_rotation_degrees"]) == horse_labels.max() + 1
