"""End-to-end behaviour on animations whose parts are known: the bundled default and synthetic ones."""

from __future__ import annotations

from pathlib import Path

import igl
import numpy as np

from nearrigid.testing.compare import adjusted_rand_index
from nearrigid.testing.synthetic import articulated_animation
from pipeline.animation import Animation
from pipeline.io.readers import read_animation
from pipeline.run import PipelineParams, segment_animation

DEFAULT = Path(__file__).resolve().parents[1] / "data" / "default.npz"


def test_default_animation_finds_its_13_known_parts():
    anim = read_animation(DEFAULT)
    with np.load(DEFAULT) as z:
        known = z["face_parts"]
    assert len(np.unique(known)) == 13
    result = segment_animation(anim, PipelineParams())
    assert result.n_parts == 13
    assert adjusted_rand_index(result.labels, known) >= 0.95


def _distance_to_assigned(P, Vc, Fc, assigned) -> np.ndarray:
    """Distance from each point ``P[i]`` to coarse triangle ``Fc[assigned[i]]`` (one query per triangle)."""
    d = np.empty(len(P))
    for c in np.unique(assigned):  # a test-side loop over the few hundred coarse faces
        rows = np.flatnonzero(assigned == c)
        d[rows] = np.sqrt(igl.point_mesh_squared_distance(P[rows], Vc, Fc[[c]])[0])
    return d


def test_fine_faces_take_the_label_of_the_nearest_coarse_face_in_the_reference_pose():
    """Frames after the first are the reference with the vertices shuffled, so any other pose
    would map fine faces to far-away coarse faces; in the reference pose each fine centroid's
    coarse face is the nearest one."""
    syn = articulated_animation("chain", n_frames=4, target_faces=3000, n_bones=3)
    rng = np.random.default_rng(1)
    X = syn.frames.copy()
    X[2:] = X[2:, rng.permutation(X.shape[1])]
    anim = Animation(frames=X, faces=syn.faces, frame_names=[f"{t}" for t in range(len(X))], source="")
    result = segment_animation(anim, PipelineParams(target_faces=600))
    coarse = result.coarse
    assert coarse is not None and len(coarse.faces) < len(syn.faces)
    P = X[0][syn.faces].mean(axis=1)
    best = np.sqrt(igl.point_mesh_squared_distance(P, coarse.frames[0], coarse.faces)[0])
    got = _distance_to_assigned(P, coarse.frames[0], coarse.faces, result.coarse_of_face)
    scale = np.ptp(X[0], axis=0).max()
    np.testing.assert_allclose(got, best, rtol=0, atol=1e-9 * scale)
