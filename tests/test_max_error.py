"""`segment --max-error E` end to end: the report's error holds on the original mesh, and the count is the fewest by one merge."""

import json

import numpy as np
import pytest

import nearrigid
from helpers import SHARED_DATA
from nearrigid.refinement.merge_errors import merge_errors
from pipeline.animation import Animation
from pipeline.cli import main
from pipeline.max_error import _round_up, hold_max_error
from pipeline.params import PipelineParams
from pipeline.run import CoarseParts, CoarseToFine
from pipeline.run import PipelineParams, segment_animation


def _segment(capsys, path, out, *extra):
    code = main([str(x) for x in ("segment", path, "-o", out, "-q", *extra)])
    _, err = capsys.readouterr()
    assert code == 0, err
    return np.load(out / "labels.npy"), json.loads((out / "report.json").read_text())


def _adjacent_parts(V, F, labels):
    g = nearrigid.dual_graph(V, F)
    li, lj = labels[g.pairs[:, 0]], labels[g.pairs[:, 1]]
    cross = li != lj
    return g, np.unique(np.sort(np.stack([li[cross], lj[cross]], axis=1), axis=1), axis=0)


def _check_bound(X, F, labels, report, E):
    """The written labels meet E on the original mesh, every part connected, and no single merge does."""
    err = nearrigid.rigidity_error(X, F, labels).overall  # measured here, not taken from the report
    np.testing.assert_allclose(report["rigidity_error"], err, rtol=1e-9)
    assert err <= E
    g, adjacent = _adjacent_parts(X[0], F, labels)
    n_pieces, _ = g.label_components(labels)
    assert n_pieces == labels.max() + 1
    merged = [nearrigid.rigidity_error(X, F, np.where(labels == b, a, labels)).overall for a, b in adjacent]
    assert min(merged) > E  # one part fewer, by any merge of two neighbours, breaks the bound
    check = report["part_count"]["max_error"]
    assert check["max_error"] == E and check["parts"] == labels.max() + 1
    np.testing.assert_allclose(check["fewer_parts_error"], min(merged), rtol=1e-9)
    return err, int(labels.max()) + 1


def test_synthetic_holds_and_a_tighter_bound_gives_more_parts(capsys, tmp_path, creature):
    path, a = creature
    found = {}
    for E in (4.0, 1.5):
        labels, report = _segment(capsys, path, tmp_path / str(E), "--max-error", E, "--target-faces", "2000")
        assert report["coarse"] is not None  # the coarse-to-fine path ran
        found[E] = _check_bound(a.frames, a.faces, labels, report, E)
    assert found[1.5][1] > found[4.0][1]
    assert found[1.5][0] < found[4.0][0]


def test_real_animation_holds_and_a_tighter_bound_gives_more_parts(capsys, tmp_path, lion):
    folder, anim = SHARED_DATA / "lion-poses", lion
    found = {}
    for E in (6.0, 4.5):
        labels, report = _segment(capsys, folder, tmp_path / str(E), "--max-error", E)
        assert report["coarse"] is not None
        found[E] = _check_bound(anim.frames, anim.faces, labels, report, E)
    assert found[4.5][1] > found[6.0][1]


def test_a_coarse_estimate_that_is_too_loose_is_searched_again(monkeypatch, creature):
    """The first search's ratio is made too small on purpose: the check on the original mesh must catch it."""
    import pipeline.max_error as me

    a = creature[1]
    anim = Animation(a.frames, a.faces, [str(i) for i in range(len(a.frames))], "creature")
    monkeypatch.setattr(me, "error_scale", lambda *args: 0.3)
    E = 2.0
    res = segment_animation(anim, PipelineParams(target_faces=2000, max_error=E))
    check = res.max_error_check
    assert check.searches >= 2 and check.error_scale > 0.3
    assert nearrigid.rigidity_error(a.frames, a.faces, res.labels).overall <= E


def test_a_bound_no_part_count_reaches_exits_2_naming_the_nearest(capsys, tmp_path, creature):
    out = tmp_path / "out"
    code = main([str(x) for x in ("segment", creature[0], "-o", out, "-q", "--max-error", "0", "--target-faces", "400")])
    _, err = capsys.readouterr()
    assert code == 2 and not out.exists()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err
    assert lines[0].startswith("nearrigid: error: --max-error:") and "cannot be reached with up to 25 parts" in lines[0]
    nearest = float(lines[0].rsplit("nearest reachable: ", 1)[1])
    assert nearest > 0


def test_round_up_keeps_three_digits_and_never_rounds_down():
    for x in (1.2345, 0.0012341, 987.61, 2.0, 5e-7):
        r = _round_up(x)
        assert r >= x and r - x < 0.01 * x
    assert _round_up(1.2345) == pytest.approx(1.24) and _round_up(2.0) == pytest.approx(2.0)


def test_merge_errors_match_the_merged_labellings(creature):
    a = creature[1]
    X, F, labels = a.frames, a.faces, nearrigid.validate.compact_labels(a.face_parts)
    _, adjacent = _adjacent_parts(X[0], F, labels)
    got, current = merge_errors(X, F, labels, adjacent)
    want = [nearrigid.rigidity_error(X, F, np.where(labels == b, a_, labels)).overall for a_, b in adjacent]
    np.testing.assert_allclose(got, want, rtol=1e-6)
    # exactly rigid known parts: ~3e-13 directly, ~1e-6 through the moments' cancellation
    np.testing.assert_allclose(current, nearrigid.rigidity_error(X, F, labels).overall, rtol=1e-9, atol=1e-4)
    # scale-free: the same animation in other units
    np.testing.assert_allclose(merge_errors(X * 1e6 + 3.0, F, labels, adjacent)[0], got, rtol=1e-9)


def test_hold_merges_parts_the_search_left_apart(creature):
    """Given more parts than the bound needs, the fine check merges down until one more merge would break it."""
    a = creature[1]
    X, F = a.frames, a.faces
    start = nearrigid.split_merge(X, F, a.face_parts, parts=16).labels
    E = 2.5
    g = nearrigid.dual_graph(X[0], F)
    ctx = CoarseToFine(X=X, F=F, Xs=X, Fs=F, graph=g)
    labels, _, check = hold_max_error(ctx, PipelineParams(max_error=E), CoarseParts(start, np.zeros(g.n_edges)), start,
                                      lambda c: c, g.pairs)
    assert check.merged > 0 and labels.max() + 1 == 16 - check.merged
    err = nearrigid.rigidity_error(X, F, labels).overall
    assert err <= E and check.fewer_parts_error > E
    _, adjacent = _adjacent_parts(X[0], F, labels)
    assert min(nearrigid.rigidity_error(X, F, np.where(labels == q, p, labels)).overall for p, q in adjacent) > E
