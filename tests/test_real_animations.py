"""The real animations in ../shared/data: the paper's horse gallop and lion."""

import numpy as np
import pytest
from scipy.cluster.vq import kmeans2

import nearrigid
from pipeline.run import PipelineParams, segment_animation


@pytest.fixture(scope="module")
def horse(shared_data):
    from pipeline.io.readers import read_animation

    return read_animation(shared_data / "horse-gallop")


@pytest.fixture(scope="module")
def horse_default(horse):
    return segment_animation(horse)


def _one_patch_per_part(frames, faces, labels):
    g = nearrigid.dual_graph(frames[0], faces)
    n_pieces, _ = g.label_components(labels)
    return n_pieces == int(labels.max()) + 1


def test_horse_gallop_default_parts(horse, horse_default):
    r = horse_default
    assert 12 <= r.n_parts <= 45
    assert _one_patch_per_part(horse.frames, horse.faces, r.labels)
    X0 = horse.frames[0]
    c = X0[horse.faces].mean(axis=1)
    lo, hi = X0.min(axis=0), X0.max(axis=0)
    height = hi[1] - lo[1]
    body = r.labels[np.argmin(np.linalg.norm(c - np.array([0.0, lo[1] + 0.65 * height, 0.0]), axis=1))]
    # Hooves: the lowest faces, one group per leg (x side, z front/back).
    low = c[:, 1] < lo[1] + 0.04 * height
    mid = np.abs(c[:, 1] - (lo[1] + 0.3 * height)) < 0.02 * height
    hoof_labels = []
    for sx in (-1, 1):
        for sz in (-1, 1):
            leg = (np.sign(c[:, 0]) == sx) & (np.sign(c[:, 2]) == sz)
            hoof = np.bincount(r.labels[low & leg]).argmax()
            hoof_labels.append(hoof)
            assert body not in set(r.labels[mid & leg]), "a leg is not cut below the body"
    assert len(set(hoof_labels)) == 4, "the four legs must be separate parts"
    assert body not in hoof_labels
    tail_tip = r.labels[np.argmin(c[:, 2])]
    assert tail_tip != body, "the tail must be cut from the body"


def test_horse_gallop_has_no_sliver_parts(horse, horse_default):
    """The fine boundary cuts may not leave a part of a few faces: each keeps the coarse size rule."""
    from nearrigid.constants import SMALL_PART_FRACTION

    g = nearrigid.dual_graph(horse.frames[0], horse.faces)
    part_area = np.bincount(horse_default.labels, weights=g.face_area)
    smallest = part_area.min() / g.face_area.sum()
    assert smallest >= SMALL_PART_FRACTION * PipelineParams().segment.stop_area, smallest


def test_horse_gallop_coarse_path_is_as_rigid_as_the_full_resolution_run(horse, horse_default):
    full = segment_animation(horse, PipelineParams(simplify=False))
    assert _one_patch_per_part(horse.frames, horse.faces, full.labels)
    ratio = horse_default.rigidity.overall / full.rigidity.overall
    assert 1 / 1.15 <= ratio <= 1.15, (horse_default.rigidity.overall, full.rigidity.overall)


def test_lion_parts_are_more_rigid_than_a_motion_blind_split(lion):
    seg = nearrigid.segment(lion.frames, lion.faces)
    assert _one_patch_per_part(lion.frames, lion.faces, seg.labels)
    ours = nearrigid.rigidity_error(lion.frames, lion.faces, seg.labels).overall
    centroids = lion.frames[0][lion.faces].mean(axis=1)
    blind = np.median(
        [
            nearrigid.rigidity_error(lion.frames, lion.faces, kmeans2(centroids, seg.n_parts, seed=s, minit="++")[1]).overall
            for s in range(3)
        ]
    )
    assert ours <= 0.9 * blind, f"K={seg.n_parts}: ours {ours:.3f} vs k-means {blind:.3f}"
