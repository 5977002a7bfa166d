"""pipeline.coarse: one coarse connectivity for every frame, following the animation."""

from __future__ import annotations


import fast_simplification
import igl
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from helpers import SHARED_DATA, read_plain_obj
from nearrigid.validate import InputError
from nearrigid.paper.gradients import degenerate_faces
from pipeline import replay
from pipeline.coarse import SimplificationError, simplify_animation

DATA = SHARED_DATA


_read_obj = read_plain_obj


@pytest.fixture(scope="module")
def horse():
    folder = DATA / "horse-gallop"
    V0, F = _read_obj(folder / "horse-gallop.obj")
    frames = [V0] + [_read_obj(folder / f"{i:04d}.obj")[0] for i in range(1, 49)]
    X = np.stack(frames)
    assert X.shape == (49, 8431, 3) and F.shape == (16843, 3)
    return X, F


@pytest.fixture(scope="module")
def coarse(horse):
    X, F = horse
    return simplify_animation(X, F)


def _diag(V):
    return float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))


def _check_clean(c):
    V, F = c.frames[0], c.faces
    assert c.frames.dtype == np.float64 and F.dtype == np.int64 and c.vertex_map.dtype == np.int64
    assert np.all(np.isfinite(c.frames))
    assert np.all((F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0]))
    assert not degenerate_faces(V, F).any()
    assert len(np.unique(np.sort(F, axis=1), axis=0)) == len(F)
    assert np.array_equal(np.unique(F), np.arange(c.frames.shape[1]))  # no unreferenced vertex


def test_horse_coarse_is_clean_and_near_target(horse, coarse):
    X, F = horse
    assert coarse.simplified
    assert coarse.frames.shape[0] == 49 and coarse.frames.shape[2] == 3
    assert abs(len(coarse.faces) - 3000) <= 150
    _check_clean(coarse)
    # fast-simplification at 2000 lands near its target too
    small = simplify_animation(X[:2], F, target_faces=2000)
    assert abs(len(small.faces) - 2000) <= 100
    _check_clean(small)


def test_frame0_is_the_simplified_reference(horse, coarse):
    X, F = horse
    points, faces, collapses = fast_simplification.simplify(X[0], F, target_count=3000, agg=5.0, return_collapses=True)
    np.testing.assert_array_equal(coarse.collapses, collapses)
    np.testing.assert_array_equal(coarse.faces, faces)
    np.testing.assert_allclose(coarse.frames[0], points, rtol=0, atol=1e-12)


def test_vertex_map_sends_vertices_to_nearby_coarse_vertices(horse, coarse):
    X, F = horse
    vm = coarse.vertex_map
    assert vm.shape == (X.shape[1],)
    assert vm.min() >= 0 and vm.max() < coarse.frames.shape[1]
    assert len(np.unique(vm)) == coarse.frames.shape[1]
    # a collapse merges neighbours, so every vertex lies within reach of its coarse vertex's
    # longest edge (measured: at most 0.87 of it; a shuffled map reaches across the horse)
    V, E = coarse.frames[0], np.concatenate([coarse.faces[:, [0, 1]], coarse.faces[:, [1, 2]], coarse.faces[:, [2, 0]]])
    longest = np.zeros(len(V))
    np.maximum.at(longest, E.ravel(), np.repeat(np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1), 2))
    dist = np.linalg.norm(X[0] - V[vm], axis=1)
    assert np.all(dist <= longest[vm])


def test_replay_gives_one_connectivity_for_all_frames(horse, coarse):
    X, F = horse
    replayed = simplify_animation(X, F, positions="replay")  # raises if any frame's replay differs
    np.testing.assert_array_equal(replayed.faces, coarse.faces)
    assert replayed.frames.shape == coarse.frames.shape
    assert np.all(np.isfinite(replayed.frames))
    # every frame of the replay really is one connectivity (independent of the code under test)
    _, ref_tri, _ = fast_simplification.replay_simplification(X[0], F, coarse.collapses)
    for t in (1, 17, 48):
        _, tri, _ = fast_simplification.replay_simplification(X[t], F, coarse.collapses)
        np.testing.assert_array_equal(tri, ref_tri)


def test_connectivity_mismatch_raises(horse, monkeypatch):
    X, F = horse
    original = fast_simplification.replay_simplification

    def flipping_replay(points, triangles, collapses):
        # the reference is replayed by pipeline.replay: the frames after it get a different face
        pts, tri, vm = original(points, triangles, collapses)
        tri = tri.copy()
        tri[0] = tri[0, ::-1]
        return pts, tri, vm

    monkeypatch.setattr(fast_simplification, "replay_simplification", flipping_replay)
    with pytest.raises(SimplificationError, match="frame 1"):
        simplify_animation(X[:3], F, positions="replay")


@pytest.mark.parametrize("positions", ["embed", "replay", "survivor"])
def test_coarse_frames_lie_on_the_fine_frames(horse, positions):
    X, F = horse
    c = simplify_animation(X, F, positions=positions)
    diag = _diag(X[0])
    limit = {"embed": 0.005, "replay": 0.015, "survivor": 1e-9}[positions]  # measured 0.16%, 0.70%, 0
    for t in range(X.shape[0]):
        d2, _, _ = igl.point_mesh_squared_distance(c.frames[t], X[t], F)
        assert np.sqrt(d2.max()) < limit * diag, f"frame {t}"


def test_thin_parts_survive(horse, coarse):
    """Tail, ears and hoofs: every fine vertex is near the coarse surface, bboxes agree."""
    X, F = horse
    diag = _diag(X[0])
    for t in (0, 10, 30):
        d2, _, _ = igl.point_mesh_squared_distance(X[t], coarse.frames[t], coarse.faces)
        assert np.sqrt(d2.max()) < 0.01 * diag, f"frame {t}"  # measured 0.21% at t = 0
        np.testing.assert_allclose(coarse.frames[t].min(axis=0), X[t].min(axis=0), rtol=0, atol=0.005 * diag)
        np.testing.assert_allclose(coarse.frames[t].max(axis=0), X[t].max(axis=0), rtol=0, atol=0.005 * diag)


@pytest.mark.parametrize("positions, atol", [("embed", 1e-10), ("survivor", 1e-12), ("replay", 1e-4)])
def test_rigid_motion_in_time_gives_rigid_coarse_motion(horse, positions, atol):
    X, F = horse
    steps = np.linspace(0.0, 1.0, 5)[:, None]
    R = Rotation.from_rotvec(steps * np.array([0.4, 1.2, -0.7])).as_matrix()
    shift = steps * np.array([1.0, 2.0, -3.0])
    moving = np.einsum("tij,nj->tni", R, X[0]) + shift[:, None]
    c = simplify_animation(moving, F, positions=positions)
    expected = np.einsum("tij,nj->tni", R, c.frames[0]) + shift[:, None]
    np.testing.assert_allclose(c.frames, expected, rtol=0, atol=atol * _diag(X[0]))


def test_rigid_motion_of_the_whole_animation_moves_the_coarse_animation(horse, coarse):
    X, F = horse
    R = Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_matrix()
    shift = np.array([3.0, -2.0, 5.0])
    frames = X[:6] @ R.T + shift
    moved = simplify_animation(frames, F)
    np.testing.assert_array_equal(moved.faces, coarse.faces)
    np.testing.assert_allclose(moved.frames, coarse.frames[:6] @ R.T + shift, rtol=0, atol=1e-9 * _diag(X[0]))


def test_below_target_is_returned_unchanged(coarse):
    X, F = coarse.frames[:4], coarse.faces
    c = simplify_animation(X, F, target_faces=len(F))
    assert not c.simplified
    np.testing.assert_array_equal(c.frames, X)
    np.testing.assert_array_equal(c.faces, F)
    np.testing.assert_array_equal(c.vertex_map, np.arange(X.shape[1]))
    assert c.collapses.shape == (0, 2)
    assert not np.shares_memory(c.frames, X) and not np.shares_memory(c.faces, F)


def test_inputs_are_not_mutated(horse):
    X, F = horse
    X4, F4 = X[:4].copy(), F.copy()
    X4.setflags(write=False)
    F4.setflags(write=False)
    for positions in ("embed", "replay", "survivor"):
        simplify_animation(X4, F4, target_faces=1000, positions=positions)
    np.testing.assert_array_equal(X4, X[:4])
    np.testing.assert_array_equal(F4, F)


def _bent_grid(k=30, T=4):
    """An open, axis-aligned flat k x k grid (flat quadrics, a long border) bending over time."""
    u, v = np.meshgrid(np.linspace(0, 1, k + 1), np.linspace(0, 1, k + 1), indexing="ij")
    u, v = u.ravel(), v.ravel()
    idx = np.arange((k + 1) ** 2).reshape(k + 1, k + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    frames = []
    for t in range(T):
        angle = 0.8 * t / max(T - 1, 1)
        frames.append(np.stack([u, v, angle * (u - 0.5) ** 2], axis=1))
    return np.stack(frames), F


def test_open_flat_mesh_stays_finite_and_keeps_its_border():
    X, F = _bent_grid()
    c = simplify_animation(X, F, target_faces=200)
    assert c.simplified and abs(len(c.faces) - 200) <= 20
    _check_clean(c)
    for t in range(X.shape[0]):
        np.testing.assert_allclose(c.frames[t].min(axis=0)[:2], [0, 0], atol=1e-9)
        np.testing.assert_allclose(c.frames[t].max(axis=0)[:2], [1, 1], atol=1e-9)
        d2, _, _ = igl.point_mesh_squared_distance(c.frames[t], X[t], F)
        assert np.sqrt(d2.max()) < 0.01


def test_flat_mesh_follows_a_rotation_exactly():
    """A flat grid's quadrics are singular only when axis-aligned; the embedding does not care."""
    X, F = _bent_grid(T=1)
    R = Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_matrix()
    c = simplify_animation(np.stack([X[0], X[0] @ R.T]), F, target_faces=200)
    np.testing.assert_allclose(c.frames[1], c.frames[0] @ R.T, rtol=0, atol=1e-12)


def test_degenerate_and_duplicate_coarse_faces_are_dropped(horse, coarse, monkeypatch):
    X, F = horse
    original = replay.replay_collapses

    def dirty_replay(points, triangles, collapses):
        pts, tri, vm = original(points, triangles, collapses)
        a, b, c = tri[0]
        mid = len(pts)  # an extra vertex on edge (a, b): the face (a, b, mid) has zero area
        pts = pts.astype(np.float64)  # in float32 the midpoint would be off the edge by round-off
        pts = np.vstack([pts, 0.5 * (pts[a] + pts[b])])
        extra = np.array([[c, b, a], [a, a, b], [a, b, mid]], dtype=tri.dtype)
        vm = vm.copy()
        vm[:5] = mid
        return pts, np.vstack([tri, extra]), vm

    monkeypatch.setattr(replay, "replay_collapses", dirty_replay)
    dirty = simplify_animation(X[:3], F)
    np.testing.assert_array_equal(dirty.faces, coarse.faces)
    _check_clean(dirty)
    np.testing.assert_array_equal(dirty.vertex_map[:5], -1)
    np.testing.assert_array_equal(dirty.vertex_map[5:], coarse.vertex_map[5:])
    # the float32 replay positions stand in for simplify's when the two disagree
    np.testing.assert_allclose(dirty.frames, coarse.frames[:3], rtol=0, atol=1e-4 * _diag(X[0]))


def test_progress_reports_every_frame(horse):
    X, F = horse
    seen = []
    simplify_animation(X[:5], F, progress=lambda done, total: seen.append((done, total)))
    assert seen == [(t, 5) for t in range(0, 6)]  # 0: drawn before the collapses are found


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"target_faces": 3}, "target_faces"),
        ({"target_faces": 2.5}, "target_faces"),
        ({"target_faces": True}, "target_faces"),
        ({"positions": "nearest"}, "positions"),
        ({"agg": -1.0}, "agg"),
    ],
)
def test_bad_arguments_raise(kwargs, match):
    X, F = _bent_grid(k=4, T=2)
    with pytest.raises(InputError, match=match):
        simplify_animation(X, F, **kwargs)


def test_bad_faces_raise():
    X, F = _bent_grid(k=4, T=2)
    with pytest.raises(InputError, match="faces"):
        simplify_animation(X, F + 1000)


@pytest.mark.slow
def test_a_stalled_simplification_reaches_the_target_from_a_jittered_reference(horse):
    """Midpoint x3 (64 coplanar children per triangle) stops one call at 31k faces; the jittered retry reaches 3,000."""
    from benchlib.ladder import apply_all_frames, subdivide_midpoint

    from nearrigid.unit_frame import unit_frame

    X, F = horse
    X = X[[0, 24]]
    for _ in range(3):
        S, F, _ = subdivide_midpoint(F, X.shape[1])
        X = apply_all_frames(S, X)
    X = unit_frame(X[0]).to_unit(X)  # as the pipeline hands it over
    keep = X.copy()
    c = simplify_animation(X, F, 3000)
    np.testing.assert_array_equal(X, keep)  # the jitter is the simplifier's copy only
    assert c.jittered and 2900 <= len(c.faces) <= 3000
    # one connectivity: the collapses replayed on the other frame give the reference's
    _, ref_tri, _ = fast_simplification.replay_simplification(X[0].copy(), F.copy(), c.collapses.copy())
    _, tri, _ = fast_simplification.replay_simplification(X[1].copy(), F.copy(), c.collapses.copy())
    np.testing.assert_array_equal(tri, ref_tri)
    diag = _diag(X[0])
    for t in range(2):
        # fine vertices near the coarse surface (0.43% measured; the second pass on the stalled
        # output instead: 18%) and coarse vertices on the fine surface
        d2, _, _ = igl.point_mesh_squared_distance(X[t, ::7], c.frames[t], c.faces)
        assert np.sqrt(d2.max()) < 0.01 * diag, f"frame {t}"
        d2, _, _ = igl.point_mesh_squared_distance(c.frames[t], X[t], F)
        assert np.sqrt(d2.max()) < 0.005 * diag, f"frame {t}"
    assert not degenerate_faces(c.frames[0], c.faces).any()
