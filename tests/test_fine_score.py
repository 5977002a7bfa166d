"""`--parts K`'s score of a trial: the original mesh's rigidity error, refitting only the parts that changed."""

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
    """horse-gallop in the pipeline's unit frame, a 1500-face coarse mesh and the paper's coarse parts."""
    from pipeline.io.readers import read_animation

    unit, _ = unit_animation(read_animation(shared_data / "horse-gallop"))
    X, F = unit.frames, unit.faces
    coarse = simplify_animation(X, F, 1500)
    cof = nearest_faces(X[0], F, coarse.frames[0], coarse.faces)
    labels = nearrigid.segment(coarse.frames, coarse.faces, method="paper").labels
    return X, F, nearrigid.dual_graph(X[0], F), cof, labels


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
    X, F, graph, cof, labels = horse
    score = FineScore(X, F, graph, cof)
    for lab in [labels] + _trials(labels, np.random.default_rng(1), 4):
        np.testing.assert_allclose(score(lab), _reference(X, F, graph, cof, lab), rtol=1e-9, atol=0)


def test_only_parts_not_seen_before_are_fitted(horse):
    X, F, graph, cof, labels = horse
    score = FineScore(X, F, graph, cof)
    first = score(labels)
    n_used = int(np.count_nonzero(nearrigid.vertex_labels(X[0], F, score.fine_labels(labels)) >= 0))
    assert score.fitted_vertices == n_used  # every part once
    # The same partition under other part numbers: nothing new to fit, exactly the same value.
    K = int(labels.max()) + 1
    renumbered = np.random.default_rng(2).permutation(K)[labels]
    assert score(renumbered) == first
    assert score.fitted_vertices == n_used
    # Two parts merged: only the parts whose vertex set is new are fitted (the union, and any
    # part a boundary vertex left or joined).
    merged = np.where(labels == 0, 1, labels)

    def vertex_sets(coarse_labels):
        vp = nearrigid.vertex_labels(X[0], F, score.fine_labels(coarse_labels))
        return {np.flatnonzero(vp == k).tobytes(): int(np.count_nonzero(vp == k)) for k in range(int(vp.max()) + 1)}

    seen = vertex_sets(labels)
    expected = sum(n for key, n in vertex_sets(merged).items() if key not in seen)
    before = score.fitted_vertices
    np.testing.assert_allclose(score(merged), _reference(X, F, graph, cof, merged), rtol=1e-9, atol=0)
    fitted = score.fitted_vertices - before
    assert 0 < fitted == expected < n_used / 2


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
