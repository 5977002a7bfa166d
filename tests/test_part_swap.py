"""The fixed-count local search (nearrigid.part_swap): split one part and merge two others in one move."""

import numpy as np
import pytest

import nearrigid
from nearrigid.refinement.part_swap import part_swap
from nearrigid.refinement.energy import RigidEnergy
from nearrigid.refinement.moves import best_split, merge_costs
from nearrigid.refinement.refine import refine


@pytest.fixture(scope="module")
def chain():
    return nearrigid.articulated_animation("chain", n_bones=5, target_faces=2000, n_frames=8, seed=1)


def _search(anim, labels, **options):
    X, F = anim.frames, anim.faces
    g = nearrigid.dual_graph(X[0], F)
    en = RigidEnergy(X, F, g, np.zeros(g.n_edges))
    res = part_swap(en, labels, lambda lab, k, cache: best_split(en, lab, k, cache), lambda lab, k: merge_costs(en, lab, k),
                    lambda lab, changed: refine(X, F, lab, graph=g, energy=en, max_iterations=2).labels, **options)
    return res, en, g


def _wrong_cuts(anim):
    """Bones 0 and 1 one part, bone 4 cut across its middle: five connected parts, two cuts misplaced."""
    truth = anim.face_parts
    c = anim.frames[0][anim.faces].mean(axis=1)
    labels = np.select([truth <= 1, truth == 2, truth == 3], [0, 1, 2], 3).astype(np.int64)
    end = truth == 4
    axis = int(np.argmax(np.ptp(c[end], axis=0)))
    labels[end & (c[:, axis] > np.median(c[end, axis]))] = 4
    return labels


def test_a_cut_moves_to_a_far_joint_at_the_same_count(chain):
    X, F, truth = chain.frames, chain.faces, chain.face_parts
    start = _wrong_cuts(chain)
    g = nearrigid.dual_graph(X[0], F)
    assert g.label_components(start)[0] == 5
    # Boundary moves alone keep the wrong cuts: a cut cannot travel from bone 4 to the 0-1 joint.
    settled = refine(X, F, start, graph=g).labels
    assert nearrigid.adjusted_rand_index(settled, truth) < 0.8
    res, en, _ = _search(chain, settled)
    assert res.swaps >= 1
    assert res.labels.max() + 1 == 5
    assert g.label_components(res.labels)[0] == 5
    assert nearrigid.adjusted_rand_index(res.labels, truth) >= 0.95
    np.testing.assert_allclose(res.energy, en.energy(res.labels), rtol=1e-12)
    assert res.energy < en.energy(settled)


def test_energy_never_rises_and_the_count_is_kept(chain):
    X, F, truth = chain.frames, chain.faces, chain.face_parts
    start = refine(X, F, _wrong_cuts(chain)).labels
    before = start.copy()
    res, en, g = _search(chain, start, max_trials=3, merges=1)
    np.testing.assert_array_equal(start, before)  # the input is not modified
    assert res.trials <= 3
    assert res.energy <= en.energy(start)
    assert np.array_equal(np.unique(res.labels), np.arange(5))


def test_the_known_parts_are_left_as_they_are(chain):
    X, F, truth = chain.frames, chain.faces, chain.face_parts
    start = refine(X, F, truth).labels
    res, en, _ = _search(chain, start)
    assert res.swaps == 0
    np.testing.assert_array_equal(res.labels, start)


def test_exact_count_through_split_merge_is_connected(chain):
    X, F, truth = chain.frames, chain.faces, chain.face_parts
    g = nearrigid.dual_graph(X[0], F)
    res = nearrigid.split_merge(X, F, _wrong_cuts(chain), parts=5, graph=g)
    assert res.n_parts == 5
    assert g.label_components(res.labels)[0] == 5
    assert nearrigid.adjusted_rand_index(res.labels, truth) >= 0.95


def _weighted_error(anim, weight):
    """Data term of the refinement energy with every face weighing ``weight`` instead of its area: a score."""
    import dataclasses

    X, F = anim.frames, anim.faces
    g = nearrigid.dual_graph(X[0], F)
    ew = RigidEnergy(X, F, dataclasses.replace(g, face_area=weight * g.face_area.sum() / weight.sum()), np.zeros(g.n_edges))

    def score(labels):
        labels = nearrigid.validate.compact_labels(labels)
        return ew.data_total(ew.fit(labels, int(labels.max()) + 1, residuals=True)[2])

    return score


def test_the_count_asked_for_follows_the_score_and_its_weights(chain):
    """Four parts of five bones: which joint to leave uncut depends on what the error counts.

    The area energy's cheapest merge joins bones 1 and 2. Weighing those two bones 30 times
    (as a densely tessellated region weighs in an error over vertices), the parts that move most
    rigidly join bones 3 and 4 instead. The search scored by that error, with that weight in the
    swaps' data term, gets there from the area optimum; the energy alone stays where it started.
    """
    X, F, truth = chain.frames, chain.faces, chain.face_parts
    g = nearrigid.dual_graph(X[0], F)
    en = RigidEnergy(X, F, g, np.zeros(g.n_edges))
    pairs, cost = merge_costs(en, truth, 5)
    np.testing.assert_array_equal(pairs, [[0, 1], [1, 2], [2, 3], [3, 4]])
    assert int(np.argmin(cost)) == 1  # bones 1 and 2: the area energy's cheapest merge

    def joined(a, b):
        return np.where(truth == b, a, truth) - (truth > b)

    weight = np.where(np.isin(truth, [1, 2]), 30.0, 1.0)
    score = _weighted_error(chain, weight)
    known = [score(joined(a, b)) for a, b in pairs]
    assert int(np.argmin(known)) == 3  # bones 3 and 4: what moves most rigidly by the weighted error
    start = joined(1, 2)

    def bone_parts(labels):
        return [int(np.bincount(labels[truth == b]).argmax()) for b in range(5)]

    plain = nearrigid.split_merge(X, F, start, parts=4, graph=g)
    p = bone_parts(plain.labels)
    assert p[1] == p[2] and len(set(p)) == 4

    res = nearrigid.split_merge(X, F, start, parts=4, graph=g, score=score, swap_weight=weight)
    assert res.n_parts == 4
    assert g.label_components(res.labels)[0] == 4
    p = bone_parts(res.labels)
    assert p[3] == p[4] and len(set(p)) == 4
    assert nearrigid.adjusted_rand_index(res.labels, joined(3, 4)) >= 0.9
    # At least as rigid as the known parts by the score (the joint between bone 2 and the
    # non-rigid union of 3 and 4 settles a few faces into bone 3, which lowers it further).
    assert score(res.labels) <= known[3] * (1 + 1e-9)
    assert score(res.labels) < 0.5 * score(plain.labels)


def test_swap_weight_is_checked(chain):
    X, F = chain.frames, chain.faces
    with pytest.raises(nearrigid.InputError, match="swap_weight"):
        nearrigid.split_merge(X, F, chain.face_parts, parts=5, swap_weight=np.zeros(len(F)))
    with pytest.raises(nearrigid.InputError, match="swap_weight"):
        nearrigid.split_merge(X, F, chain.face_parts, parts=5, swap_weight=np.ones(3))


def test_a_move_far_above_the_score_is_turned_down_unsettled(chain):
    X, F = chain.frames, chain.faces
    g = nearrigid.dual_graph(X[0], F)
    en = RigidEnergy(X, F, g, np.zeros(g.n_edges))
    score = _weighted_error(chain, np.ones(len(F)))
    start = refine(X, F, _wrong_cuts(chain)).labels

    def run(screen):
        settled, ticks = [], []

        def settle(lab, changed):
            settled.append(score(lab))
            return refine(X, F, lab, graph=g, energy=en, max_iterations=2).labels

        res = part_swap(en, start, lambda lab, k, cache: best_split(en, lab, k, cache), lambda lab, k: merge_costs(en, lab, k),
                        settle, score=score, screen=screen, max_trials=40, progress=lambda i, n: ticks.append((i, n)))
        assert ticks == [(i, 40) for i in range(1, res.trials + 1)]  # every move counted, screened or settled
        return res, settled

    full, settled_all = run(np.inf)
    assert len(settled_all) == full.trials
    screened, settled = run(0.0)
    # Without a margin only the moves not above the start's score before settling are settled.
    assert len(settled) < screened.trials
    assert max(settled) <= score(start) * (1 + 1e-12)
    assert score(screened.labels) <= score(start)
    assert screened.labels.max() + 1 == start.max() + 1


def test_split_merge_counts_its_moves_with_parts_only(chain):
    X, F = chain.frames, chain.faces
    g = nearrigid.dual_graph(X[0], F)
    ticks = []
    res = nearrigid.split_merge(X, F, _wrong_cuts(chain), parts=5, graph=g, progress=lambda i, n: ticks.append((i, n)))
    total = ticks[-1][1]
    assert ticks[-1] == (total, total) and len(ticks) >= 3
    assert ticks.count((total, total)) == 1  # a bar ends its line once
    assert all(n == total for _, n in ticks)
    assert [i for i, _ in ticks] == sorted(i for i, _ in ticks)
    # One tick per move, counted from 1 (a split, a merge, then the swaps evaluated); a search that
    # ends before its bound jumps to the total.
    steps = [i for i, _ in ticks]
    assert steps[:-1] == list(range(1, len(steps))) and steps[-1] in (len(steps), total)
    assert len(steps) > 3
    # Splits to K + 1 (over-split by 20 %), one merge back, then at most PART_SWAP_TRIALS swaps.
    from nearrigid.constants import PART_SWAP_TRIALS

    assert total == 2 + PART_SWAP_TRIALS
    assert res.n_parts == 5
    ticks.clear()
    nearrigid.split_merge(X, F, _wrong_cuts(chain), graph=g, progress=lambda i, n: ticks.append((i, n)))
    assert ticks == []  # the default's count is a few moves: no progress


def test_the_search_ends_after_patience_moves_turned_down(chain):
    """A score nothing lowers: every move is turned down, so the search stops after ``patience`` of them."""
    X, F = chain.frames, chain.faces
    start = refine(X, F, _wrong_cuts(chain)).labels
    settled = []

    def settle(lab, changed):
        settled.append(1)
        return lab

    def run(**options):
        settled.clear()
        g = nearrigid.dual_graph(X[0], F)
        en = RigidEnergy(X, F, g, np.zeros(g.n_edges))
        return part_swap(en, start, lambda lab, k, cache: best_split(en, lab, k, cache), lambda lab, k: merge_costs(en, lab, k),
                         settle, score=lambda lab: 1.0, screen=np.inf, max_trials=40, **options)

    unbounded = run(patience=1000)
    assert unbounded.swaps == 0
    assert unbounded.trials > 16  # enough moves exist to see the patience end the search
    res = run(patience=6)
    assert (res.trials, res.swaps, len(settled)) == (6, 0, 6)
    np.testing.assert_array_equal(res.labels, start)
    # By default two moves per part, at least two splits' merges: 16 here (five parts, 8 merges).
    from nearrigid.constants import PART_SWAP_MERGES, PART_SWAP_PATIENCE

    assert max(PART_SWAP_PATIENCE * 5, 2 * PART_SWAP_MERGES) == 16
    assert run().trials == min(16, unbounded.trials)
    assert run(merges=2, patience=None).trials == 10  # 2 K: five parts
    # A kept move starts the count again: the first move kept, then six turned down.
    scores = iter([1.0] + [0.5] * 100)
    g = nearrigid.dual_graph(X[0], F)
    en = RigidEnergy(X, F, g, np.zeros(g.n_edges))
    res = part_swap(en, start, lambda lab, k, cache: best_split(en, lab, k, cache), lambda lab, k: merge_costs(en, lab, k),
                    lambda lab, changed: refine(X, F, lab, graph=g, energy=en, max_iterations=1).labels,
                    score=lambda lab: next(scores), screen=np.inf, max_trials=40, patience=6)
    assert (res.swaps, res.trials) == (1, 7)


def test_a_start_far_above_the_count_is_merged_down_without_splits(chain):
    """Ten parts (every bone halved) asked for five: no split first, five merges, then the swaps."""
    X, F, truth = chain.frames, chain.faces, chain.face_parts
    c = X[0][F].mean(axis=1)
    halves = np.zeros(len(F), dtype=np.int64)
    for b in range(5):
        bone = truth == b
        axis = int(np.argmax(np.ptp(c[bone], axis=0)))
        halves[bone] = c[bone, axis] > np.median(c[bone, axis])
    start = 2 * truth + halves
    g = nearrigid.dual_graph(X[0], F)
    assert g.label_components(start)[0] == 10
    ticks = []
    res = nearrigid.split_merge(X, F, start, parts=5, graph=g, progress=lambda i, n: ticks.append((i, n)))
    from nearrigid.constants import PART_SWAP_TRIALS

    assert ticks[-1][1] == 5 + PART_SWAP_TRIALS  # 10 -> 5 by merges alone (not up to 11 and back)
    assert res.n_parts == 5
    assert nearrigid.adjusted_rand_index(res.labels, truth) >= 0.95
