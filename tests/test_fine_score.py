"""`--parts K`'s score of a trial: the original mesh's rigidity error, from moments summed again only where parts changed."""

from __future__ import annotations

import numpy as np
import pytest

import nearrigid
import pipeline.run as run
from pipeline.coarse import simplify_animation
from pipeline.fine_score import FineScore
from pipeline.propagate import nearest_faces
from pipeline.units import unit_animation


@pytest.fixture(scope="module")
def horse(shared_data):
    """horse-gallop in the pipeline's unit frame, a 1500-face coarse mesh, the paper's coarse parts and coarse centroids."""
    from pipeline.io.readers import read_animation

    unit, _ = unit_animation(read_animation(shared_data / "horse-gallop"))
    X, F = unit.frames, unit.faces
    coarse = simplify_animation(X, F, 1500)
    cof = nearest_faces(X[0], F, coarse.frames[0], coarse.faces)
    labels = nearrigid.segment(coarse.frames, coarse.faces, method="paper").labels
    centroids = coarse.frames[0][coarse.faces].mean(axis=1)
    return X, F, nearrigid.dual_graph(X[0], F), cof, labels, centroids


def _reference(X, F, graph, cof, coarse_labels):
    """The score as the pipeline computed it before the cache: everything refitted."""
    fine = nearrigid._validate.compact_labels(nearrigid.merge_islands(graph, coarse_labels[cof]))
    return nearrigid.rigidity_error(X, F, fine).overall


def _trials(labels, rng, n):
    """Labellings a swap could try: one part handed to another, two parts merged, a part renumbered."""
    K = int(labels.max()) + 1
    out = []
    for _ in range(n):
        lab = labels.copy()
        a, b = rng.choice(K, size=2, replace=False)
        lab[lab == a] = b
        out.append(lab)
    return out


def test_equals_the_reports_rigidity_error_of_the_carried_labels(horse):
    X, F, graph, cof, labels, _ = horse
    score = FineScore(X, F, graph, cof)
    for lab in [labels] + _trials(labels, np.random.default_rng(1), 4):
        np.testing.assert_allclose(score(lab), _reference(X, F, graph, cof, lab), rtol=1e-9, atol=0)


def test_moments_are_summed_again_only_for_vertices_that_changed_part(horse):
    X, F, graph, cof, labels, coarse_centroids = horse
    score = FineScore(X, F, graph, cof)
    first = score(labels)
    n_used = int(np.count_nonzero(nearrigid.vertex_labels(X[0], F, score.fine_labels(labels)) >= 0))
    assert score.summed_vertices == n_used  # every vertex once
    # The same partition under other part numbers: nothing to sum again, exactly the same value.
    K = int(labels.max()) + 1
    renumbered = np.random.default_rng(2).permutation(K)[labels]
    assert score(renumbered) == first
    assert score.summed_vertices == n_used
    # Two parts merged: the union's moments are the sum of theirs; at most the few vertices
    # whose majority part changed are summed again.
    merged = np.where(labels == 0, 1, labels)
    before = score.summed_vertices
    np.testing.assert_allclose(score(merged), _reference(X, F, graph, cof, merged), rtol=1e-9, atol=0)
    assert score.summed_vertices - before < 0.01 * n_used
    # The largest part cut in two across its longest axis: the smaller half is summed (into its
    # new part and out of the part that carries the old one), at most the old part's vertices.
    big = int(np.argmax(np.bincount(labels)))
    inside = np.flatnonzero(labels == big)
    c = coarse_centroids[inside]
    axis = int(np.argmax(c.max(axis=0) - c.min(axis=0)))
    split = labels.copy()
    split[inside[c[:, axis] > np.median(c[:, axis])]] = K
    fine = score.fine_labels(labels)
    fine_big = int(np.bincount(fine[labels[cof] == big]).argmax())
    n_big = int(np.count_nonzero(nearrigid.vertex_labels(X[0], F, fine) == fine_big))
    before = score.summed_vertices
    np.testing.assert_allclose(score(split), _reference(X, F, graph, cof, split), rtol=1e-9, atol=0)
    summed = score.summed_vertices - before
    assert 0 < summed <= n_big + 0.01 * n_used
    assert summed < 0.5 * n_used


def test_parts_k_labels_equal_those_of_the_uncached_score(shared_data, monkeypatch):
    """The swap decides by the score: the cached one must lead to exactly the same parts.

    horse-gallop at K = 20 on a 1500-face coarse mesh: the swap scores its start and eight trials.
    """
    from pipeline.io.readers import read_animation

    anim = read_animation(shared_data / "horse-gallop")
    params = run.PipelineParams(parts=20, target_faces=1500)
    cached = run.segment_animation(anim, params)

    class Uncached:
        def __init__(self, X, F, graph, cof):
            self.args = (X, F, graph, cof)
            self.calls = 0

        def __call__(self, labels):
            self.calls += 1
            return _reference(*self.args, np.asarray(labels))

    made = []
    monkeypatch.setattr("pipeline.fine_score.FineScore", lambda *a: made.append(Uncached(*a)) or made[-1])
    plain = run.segment_animation(anim, params)
    assert made and made[0].calls > 1  # the swap scored its start and at least one trial
    np.testing.assert_array_equal(cached.labels, plain.labels)
    assert cached.labels.max() + 1 == 20
