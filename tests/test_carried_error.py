"""The rigidity error of coarse labels carried to the fine mesh at the coarse mesh's cost (carried_error)."""

import numpy as np
import pytest

import nearrigid
from nearrigid.refinement import carried_error as ce_module
from nearrigid.refinement.carried_error import carried_error
from test_propagated_error import coarse_fine  # noqa: F401 (the same fixture)


def _direct(X, F, face_map, labels):
    return nearrigid.rigidity_error(X, F, nearrigid.validate.compact_labels(labels[face_map])).overall


def _labellings(labels, c):
    one = np.flatnonzero(labels == 2)
    split = labels.copy()
    split[one[: len(one) // 2]] = labels.max() + 1  # a part more
    scattered = labels.copy()
    scattered[::7] = 4  # parts in many pieces: islands are scored where they are
    # Numbered backwards: ties between parts at a vertex go to the lower part of the fine numbering.
    backwards = labels.max() - labels
    return labels, np.where(labels == 3, 5, labels), split, scattered, backwards, np.zeros(c, dtype=np.int64)


@pytest.mark.parametrize("rows", [True, False])
def test_equals_the_rigidity_error_of_the_carried_labels(coarse_fine, monkeypatch, rows):
    X, F, g, face_map, c, labels = coarse_fine
    if not rows:
        monkeypatch.setattr(ce_module, "_SHARED_VALUES", 0)  # the shared vertices summed at every call
    X0, labels0 = X.copy(), labels.copy()
    score = carried_error(X, F, g, face_map, c)
    for lab in _labellings(labels, c):
        expected = _direct(X, F, face_map, lab)
        assert expected > 0.1
        np.testing.assert_allclose(score(lab), expected, rtol=1e-9)
    np.testing.assert_array_equal(X, X0)
    np.testing.assert_array_equal(labels, labels0)


def test_most_vertices_are_decided_by_one_coarse_face(coarse_fine):
    X, F, g, face_map, c, _ = coarse_fine
    v, _, decided = ce_module._coarse_shares(F, face_map, nearrigid.unit_face_areas(X[0], F), c)
    np.testing.assert_array_equal(v, np.arange(X.shape[1]))  # closed mesh: every vertex, once
    # About six fine faces per coarse face here: most vertices still have a majority coarse face.
    assert 0.5 < decided.mean() < 1.0


def test_close_to_propagated_error_which_merges_the_islands(coarse_fine):
    X, F, g, face_map, c, labels = coarse_fine
    ours, theirs = carried_error(X, F, g, face_map, c), nearrigid.propagated_error(X, F, g, face_map, c)
    np.testing.assert_array_equal(ours.face_weight, theirs.face_weight)
    fine = labels[face_map]
    assert g.label_components(fine)[0] > len(np.unique(fine))  # the nearest coarse face leaves islands
    # Few faces at the coarse boundaries of ragged parts (six fine faces per coarse face): the
    # errors differ by 14 % here; islands count where they are, each vertex in its own part.
    np.testing.assert_allclose(ours(labels), theirs(labels), rtol=0.2)
    assert ours(labels) != theirs(labels)


def test_far_from_unit_scale_it_is_the_direct_error(coarse_fine):
    X, F, g, face_map, c, labels = coarse_fine
    tiny = X * 1e-60
    score = carried_error(tiny, F, nearrigid.dual_graph(tiny[0], F), face_map, c)
    np.testing.assert_allclose(score(labels), _direct(tiny, F, face_map, labels), rtol=1e-9)


def test_a_bad_face_map_is_refused(coarse_fine):
    X, F, g, face_map, c, _ = coarse_fine
    with pytest.raises(nearrigid.InputError, match="face_map"):
        carried_error(X, F, g, face_map[:-1])
    with pytest.raises(nearrigid.InputError, match="face_map"):
        carried_error(X, F, g, face_map - 1)


@pytest.mark.parametrize("rows", [True, False])
def test_a_walk_of_small_moves_scores_as_each_labelling_alone(coarse_fine, monkeypatch, rows):
    """Every call after the first updates the nearest recent sum: the same error as a fresh scorer's."""
    X, F, g, face_map, c, labels = coarse_fine
    if not rows:
        monkeypatch.setattr(ce_module, "_SHARED_VALUES", 0)
    rng = np.random.default_rng(5)
    score = carried_error(X, F, g, face_map, c)
    lab = labels.copy()
    seen = []
    for step in range(30):
        lab = lab.copy()
        lab[rng.choice(c, 12, replace=False)] = rng.integers(0, lab.max() + 2)  # a few faces, sometimes a new part
        if step % 7 == 3:
            lab[lab == lab.max()] = 0  # a part emptied: the count shrinks
        lab = np.unique(lab, return_inverse=True)[1]
        seen.append(lab)
        np.testing.assert_allclose(score(lab), _direct(X, F, face_map, lab), rtol=1e-9)
    # Back to earlier labellings (the recent sums, or a chain of updates from them).
    for lab in seen[::-3]:
        np.testing.assert_allclose(score(lab), _direct(X, F, face_map, lab), rtol=1e-9)


def test_the_same_labels_twice_and_a_change_away_from_every_shared_vertex(coarse_fine):
    """No shared vertex to decide again (nothing moved, or only faces none of them touch): the recent parts stand."""
    X, F, g, face_map, c, labels = coarse_fine
    score = carried_error(X, F, g, face_map, c)
    expected = _direct(X, F, face_map, labels)
    np.testing.assert_allclose(score(labels), expected, rtol=1e-9)
    np.testing.assert_allclose(score(labels.copy()), expected, rtol=1e-9)
    # A coarse face with no shared vertex (all its fine vertices decided by it) moved to another part.
    area = nearrigid.unit_face_areas(X[0], F)
    v, _, decided = ce_module._coarse_shares(F, face_map, area, c)
    sp_ = ce_module._SharedParts(F, face_map, area, v[~decided], c)
    alone = np.flatnonzero(np.diff(sp_.around_start) == 0)
    assert len(alone) > 0
    moved = labels.copy()
    moved[alone[0]] = (labels[alone[0]] + 1) % (labels.max() + 1)
    np.testing.assert_allclose(score(moved), _direct(X, F, face_map, moved), rtol=1e-9)


def test_shared_parts_with_nothing_to_decide_again_are_the_recent_ones(coarse_fine):
    X, F, g, face_map, c, labels = coarse_fine
    area = nearrigid.unit_face_areas(X[0], F)
    v, _, decided = ce_module._coarse_shares(F, face_map, area, c)
    parts_of = ce_module._SharedParts(F, face_map, area, v[~decided], c)
    rank = np.arange(labels.max() + 1)
    part = parts_of(labels, rank)
    lab, _, tie = parts_of.recent[-1]
    parts_of.recent[-1] = (lab, part, np.zeros_like(tie))  # no ties: the same labels leave no vertex to decide
    np.testing.assert_array_equal(parts_of(labels.copy(), rank), part)


def test_moved_row_sums_are_the_sparse_change_product_bit_for_bit():
    # The walk's updates must equal the sparse +1/-1 product they replace to the last bit
    # (the same matrix, so the same order of additions), zeros' signs included.
    import scipy.sparse as sp

    rng = np.random.default_rng(0)
    for _ in range(50):
        c, w, K = int(rng.integers(5, 300)), int(rng.integers(2, 80)), int(rng.integers(2, 12))
        table = rng.standard_normal((c, w)) * 10.0 ** rng.integers(-5, 5)
        table[rng.random((c, w)) < 0.2] = 0.0
        moved = np.sort(rng.choice(c, int(rng.integers(1, c)), replace=False))
        fro = rng.integers(0, K, len(moved))
        to = (fro + rng.integers(1, K, len(moved))) % K
        change = sp.csr_matrix((np.r_[np.ones(len(moved)), -np.ones(len(moved))], (np.r_[to, fro], np.r_[moved, moved])), shape=(K, c))
        want = np.asarray(change @ table)
        got = ce_module.moved_row_sums(table, moved, to, fro, K)
        assert got.shape == (K, w) and got.tobytes() == want.tobytes()


def test_the_shared_vertices_around_each_coarse_face_are_those_its_fine_faces_touch(coarse_fine):
    X, F, g, face_map, c, labels = coarse_fine
    area = nearrigid.unit_face_areas(X[0], F)
    v, _, decided = ce_module._coarse_shares(F, face_map, area, c)
    shared = v[~decided]
    parts_of = ce_module._SharedParts(F, face_map, area, shared, c)
    pos = {int(s): k for k, s in enumerate(shared)}
    for cf in np.random.default_rng(4).choice(c, 25, replace=False):
        want = sorted({pos[int(x)] for x in F[face_map == cf].ravel() if int(x) in pos})
        got = parts_of.around_vertex[parts_of.around_start[cf]:parts_of.around_start[cf + 1]]
        np.testing.assert_array_equal(np.sort(got), want)
