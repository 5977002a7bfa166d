"""The rigidity error of coarse labels on the fine mesh (nearrigid.propagated_error), and --parts on lion-poses."""


import numpy as np
import pytest

import nearrigid
from nearrigid.refinement import propagated_error as pe_module



@pytest.fixture(scope="module")
def coarse_fine():
    from pipeline.coarse import simplify_animation
    from pipeline.propagate import nearest_faces

    a = nearrigid.articulated_animation("quadruped", target_faces=5000, n_frames=6, seed=3)
    X, F = a.frames, a.faces
    c = simplify_animation(X, F, 800)
    face_map = nearest_faces(X[0], F, c.frames[0], c.faces)
    # Parts that are not the known ones, so that every part's fit leaves residuals.
    cen = c.frames[0][c.faces].mean(axis=1)
    seeds = cen[np.random.default_rng(0).choice(len(cen), 9, replace=False)]
    coarse_labels = np.argmin(((cen[:, None] - seeds[None]) ** 2).sum(axis=-1), axis=1).astype(np.int64)
    return X, F, nearrigid.dual_graph(X[0], F), face_map, len(c.faces), coarse_labels


def _direct(X, F, g, face_map, labels):
    fine = nearrigid.validate.compact_labels(nearrigid.merge_islands(g, labels[face_map]))
    return nearrigid.rigidity_error(X, F, fine).overall


@pytest.mark.parametrize("table", [True, False])
def test_equals_the_rigidity_error_of_the_carried_labels(coarse_fine, monkeypatch, table):
    X, F, g, face_map, c, labels = coarse_fine
    if not table:
        monkeypatch.setattr(pe_module, "_TABLE_VALUES", 0)  # the one-pass-over-frames path
    X0, labels0 = X.copy(), labels.copy()
    score = nearrigid.propagated_error(X, F, g, face_map, c)
    one = np.flatnonzero(labels == 2)
    split = labels.copy()
    split[one[: len(one) // 2]] = labels.max() + 1  # a part more than the first call's
    # Without the table, calls after the first update its sums by the vertices that changed
    # part (a merge, a split, back), and a labelling far from it is summed afresh.
    for lab in (labels, np.where(labels == 3, 5, labels), split, labels, np.zeros(c, dtype=np.int64), split):
        expected = _direct(X, F, g, face_map, lab)
        assert expected > 0.1
        np.testing.assert_allclose(score(lab), expected, rtol=1e-9)
    np.testing.assert_array_equal(X, X0)
    np.testing.assert_array_equal(labels, labels0)


@pytest.mark.parametrize("recent, updates", [(1, 1), (2, 3), (8, 32)])
def test_updates_from_the_nearest_recent_sum_stay_exact(coarse_fine, monkeypatch, recent, updates):
    X, F, g, face_map, c, labels = coarse_fine
    monkeypatch.setattr(pe_module, "_TABLE_VALUES", 0)
    monkeypatch.setattr(pe_module, "_RECENT_SUMS", recent)
    monkeypatch.setattr(pe_module, "_MAX_UPDATES", updates)
    score = nearrigid.propagated_error(X, F, g, face_map, c)
    # A search's pattern: trials made from the current labels, some kept (the current labels move on).
    rng = np.random.default_rng(1)
    current = labels.copy()
    for step in range(12):
        trial = current.copy()
        k = rng.integers(0, current.max() + 1)
        trial[current == k] = (k + 1) % (current.max() + 1)
        np.testing.assert_allclose(score(trial), _direct(X, F, g, face_map, trial), rtol=1e-9)
        if step % 3 == 0:
            current = trial


def test_a_large_mesh_is_scored_on_a_fixed_sample_of_its_vertices(coarse_fine, monkeypatch):
    X, F, g, face_map, c, labels = coarse_fine
    monkeypatch.setattr(pe_module, "_TABLE_VALUES", 0)
    monkeypatch.setattr(pe_module, "_EXACT_VERTICES", 100)
    monkeypatch.setattr(pe_module, "_SAMPLE_VERTICES", X.shape[1] // 3)
    score = nearrigid.propagated_error(X, F, g, face_map, c)
    sample = np.sort(np.random.default_rng(0).choice(X.shape[1], X.shape[1] // 3, replace=False))
    diag = np.linalg.norm(X[0].max(axis=0) - X[0].min(axis=0))
    for lab in (labels, np.where(labels == 3, 5, labels), labels):
        vp = nearrigid.vertex_labels(X[0], F, lab[face_map])[sample]
        sub = X[:, sample]
        sub_diag = np.linalg.norm(sub[0].max(axis=0) - sub[0].min(axis=0))
        expected = nearrigid.piecewise_rigid_error(sub, vp).overall * sub_diag / diag
        np.testing.assert_allclose(score(lab), expected, rtol=1e-9)
        # An estimate of the whole mesh's error: a third of the vertices is within a few percent.
        np.testing.assert_allclose(score(lab), _direct(X, F, g, face_map, lab), rtol=0.05)


def test_face_weight_counts_the_fine_vertices(coarse_fine):
    X, F, g, face_map, c, _ = coarse_fine
    w = nearrigid.propagated_error(X, F, g, face_map, c).face_weight
    assert w.shape == (c,)
    np.testing.assert_allclose(w.sum(), X.shape[1], rtol=1e-12)  # closed mesh: every vertex referenced
    # A coarse face's weight is its fine faces' share: about half a vertex per fine face.
    per_face = np.bincount(face_map, minlength=c)
    used = per_face > 0
    np.testing.assert_allclose(w[used] / per_face[used], 0.5, atol=0.35)
    assert np.all(w[~used] == 0)


def test_a_bad_face_map_is_refused(coarse_fine):
    X, F, g, face_map, c, _ = coarse_fine
    with pytest.raises(nearrigid.InputError, match="face_map"):
        nearrigid.propagated_error(X, F, g, face_map[:-1])
    with pytest.raises(nearrigid.InputError, match="face_map"):
        nearrigid.propagated_error(X, F, g, face_map - 1)


#: Dem Bones rigid (py-dem-bones 0.13.1, max_influences=1) on lion-poses with 30 bones, measured
#: with nearrigid.piecewise_rigid_error by scripts/bench_quality (scripts/bench_results/quality.json).
DEM_BONES_LION_30 = 3.1064


@pytest.mark.slow
def test_lion_at_30_parts_moves_as_rigidly_as_dem_bones(lion):
    from pipeline.run import PipelineParams, segment_animation

    res = segment_animation(lion, PipelineParams(parts=30))
    labels = res.labels
    assert int(labels.max()) + 1 == 30
    g = nearrigid.dual_graph(lion.frames[0], lion.faces)
    assert g.label_components(labels)[0] == 30
    err = nearrigid.piecewise_rigid_error(lion.frames, nearrigid.vertex_labels(lion.frames[0], lion.faces, labels)).overall
    np.testing.assert_allclose(err, res.rigidity.overall, rtol=1e-9)
    assert err <= DEM_BONES_LION_30
