"""The Dem Bones wrapper the benchmarks compare against (scripts/peers/dembones.py).

Dem Bones is a benchmark peer only; these tests check that the wrapper reads its weights and
transforms the right way round, on animations whose exact skin is known.
"""

import numpy as np

import nearrigid
from peers import dembones  # scripts/ is on the path (conftest)


def test_rigid_skin_recovers_exactly_rigid_parts():
    syn = nearrigid.two_bone_bend(n_frames=6, target_faces=1500)
    model = dembones.solve(syn.frames, syn.faces, 2, max_influences=1)
    assert model.weights.shape == (syn.frames.shape[1], 2)
    assert model.transforms.shape == (len(syn.frames), 2, 3, 4)
    np.testing.assert_array_equal(np.count_nonzero(model.weights, axis=1), 1)
    assert model.n_bones == 2
    assert nearrigid.adjusted_rand_index(model.vertex_bone, syn.vertex_parts) > 0.95
    ours = nearrigid.piecewise_rigid_error(syn.frames, model.vertex_bone).overall
    truth = nearrigid.piecewise_rigid_error(syn.frames, syn.vertex_parts).overall
    assert truth < 1e-6
    assert ours < 1.0
    # With one bone per vertex the solver's own transforms are least-squares rigid fits: its
    # reconstruction is no better than the refitted one and close to it.
    own = dembones.lbs_error(syn.frames, model)
    assert ours - 1e-9 <= own <= ours * 1.05 + 1e-6


def test_smooth_skin_reconstructs_a_blended_animation():
    syn = nearrigid.two_bone_bend(n_frames=6, target_faces=1500, blend=0.3)
    X = syn.frames
    model = dembones.solve(X, syn.faces, 2, max_influences=4)
    np.testing.assert_allclose(model.weights.sum(axis=1), 1.0, atol=1e-6)
    P = model.positions()
    assert P.shape == X.shape
    # Blended joint: one bone per vertex cannot follow it, blended weights nearly can.
    rigid = nearrigid.piecewise_rigid_error(X, syn.vertex_parts).overall
    smooth = dembones.lbs_error(X, model)
    assert rigid > 1.0
    assert smooth < rigid / 3
    # lbs_error is the Kavan form of exactly these positions.
    d = np.linalg.norm(X[0].max(axis=0) - X[0].min(axis=0))
    np.testing.assert_allclose(smooth, 1000 * np.sqrt(((P - X) ** 2).mean()) / d, rtol=1e-12)
