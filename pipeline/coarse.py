"""A coarse animation with one connectivity: simplify the reference pose, carry every frame along.

The segmentation (Lee, Wang & Chen 2006, Sec. 3) runs on a ~3k-face mesh; this module makes that
mesh. ``fast_simplification.simplify`` decimates ``frames[0]`` by quadric edge collapses and
records the collapses; ``fast_simplification.replay_simplification`` replays them on the
reference pose, which fixes the coarse connectivity and the map from original to coarse vertices.

One call can stop far short of the target: on a mesh whose original triangles were each split
into many exactly coplanar ones (the horse midpoint-subdivided three times, 1.08M faces) it ends
at 31k faces for a 3,000 target, its last 40 sweeps removing a few hundred faces each. The
simplifier alone then gets a copy of the reference pose with every vertex moved in its tangent
plane by up to ``STALL_JITTER`` of its longest edge (deterministic): exact coplanarity and
collinearity gone, the same call reaches 3,000 faces there, fine vertices at most 0.43% of the
diagonal from the coarse surface (0.21% for the original horse at 3,000 faces). Calling the
simplifier again on its own stalled output reached the target too, but from quadrics of the
stalled mesh's slivers: 18% of the diagonal. The collapses are replayed on the true poses, so the
coarse mesh is still one connectivity for every frame.

Where the coarse vertices go in the other frames is a choice (``positions``):

``"embed"`` (default)
    Each coarse reference vertex is attached to its closest fine reference face by affine
    coordinates ``p = v1 + a (v2 - v1) + b (v3 - v1) + c n`` (``n`` the unit face normal), and
    frame ``t`` evaluates the same coordinates on the fine face at ``t``. Exact in frame 0,
    exactly rigid under rigid motions, and as smooth in time as the fine animation. About 0.9 ms
    per frame on horse-gallop after a ~70 ms closest-point set-up.
``"replay"``
    Replay the collapses on every frame. Replay re-solves each collapse's quadric on that frame's
    own geometry (float32 inside fast-simplification), so the optimum slides tangentially over
    nearly flat regions from frame to frame. Measured on horse-gallop at 3k faces: coarse vertices
    swim up to 5.7% of the bounding-box diagonal relative to the embedding, and the area-weighted
    median over faces and frames of ``max |log singular value|`` of the deformation gradients is
    0.22, against 0.106 on the fine mesh and 0.13 with the embedding. That spurious strain is
    exactly what the segmentation measures, hence not the default. Worse, a flat region's quadric
    is singular exactly only when it is axis-aligned: on a flat unit grid rotated in a later frame,
    replay put coarse vertices 1e4 units off the surface. A warning is logged when a replayed
    vertex strays more than 10% of the diagonal from its surviving original vertex. About 8 ms
    per frame.
``"survivor"``
    Take each coarse vertex at the original vertex that was never collapsed into another one.
    Exact and cheapest (0.1 ms per frame), but frame 0 is then not the quadric-optimal coarse
    mesh and the strain measure above is 0.14.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import numpy as np

from nearrigid import validate as _validate
from nearrigid.paper.gradients import degenerate_faces

log = logging.getLogger(__name__)

#: Decimation aggressiveness handed to fast-simplification. Measured on horse-gallop at 2k-5k
#: faces: 5 cuts the Hausdorff distance of the default 7 by a third (0.21% vs 0.34% of the diagonal at
#: 3k faces) and has half the slivers (2.5% vs 4.6% of faces with a min angle under 5 degrees);
#: 3 is barely better and misses small targets (1396 faces for a 1000 target), 1 stalls at 15.6k.
DEFAULT_AGG = 5.0

POSITION_MODES = ("embed", "replay", "survivor")

#: When a call stops above the target it is repeated on a copy of the reference pose with every
#: vertex moved in its tangent plane by up to this fraction of its longest edge (module
#: docstring). Midpoint x3 horse at 3,000 faces, max / mean distance of fine vertices to the coarse
#: surface in % of the diagonal: 0.001 -> 1.8 / 0.22 (3,010 faces), 0.005 -> 0.63 / 0.070,
#: 0.01 -> 0.43 / 0.059, 0.03 -> 0.41 / 0.063, 0.1 -> stalls again at 12k faces.
STALL_JITTER = 0.01


class SimplificationError(RuntimeError):
    """Simplification produced something unusable (mixed connectivity, no faces, non-finite)."""


@dataclass(frozen=True, eq=False)
class CoarseAnimation:
    """A simplified animation: every frame shares ``faces``.

    Attributes
    ----------
    frames : (T, nc, 3) float64
        Coarse vertex positions; ``frames[0]`` is the coarse reference pose.
    faces : (mc, 3) int64
        The one coarse connectivity, free of repeated indices, zero-area and duplicate faces.
    vertex_map : (n,) int64
        Original vertex -> coarse vertex it was collapsed into, ``-1`` if it has none (it was
        unreferenced in the input, or its coarse vertex was dropped with a degenerate face).
    collapses : (k, 2) int64
        ``collapses[i] = [i0, i1]``: at step ``i`` original vertex ``i1`` merged into ``i0``
        (fast-simplification's record; empty when not simplified).
    simplified : bool
        False when the input already had at most ``target_faces`` faces and came back unchanged.
    positions : str
        How the non-reference frames were placed, one of ``POSITION_MODES``.
    anchor_faces : (nc,) int64 or None
        For ``positions="embed"``: the fine face each coarse vertex rides on.
    anchor_coords : (nc, 3) float64 or None
        For ``positions="embed"``: its affine coordinates ``(a, b, c)`` on that face.
    jittered : bool
        The collapses came from the tangentially jittered reference pose (``STALL_JITTER``).
    """

    frames: np.ndarray
    faces: np.ndarray
    vertex_map: np.ndarray
    collapses: np.ndarray
    simplified: bool
    positions: str = "embed"
    anchor_faces: np.ndarray | None = None
    anchor_coords: np.ndarray | None = None
    jittered: bool = False


def simplify_animation(
    frames,
    faces,
    target_faces: int = 3000,
    progress: Callable[[int, int], None] | None = None,
    *,
    agg: float = DEFAULT_AGG,
    positions: str = "embed",
) -> CoarseAnimation:
    """Simplify an animation to about ``target_faces`` faces with one connectivity for all frames.

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose; it alone decides the simplification.
    faces : (m, 3) int64
    target_faces : int, default 3000
        Wanted number of coarse faces. Meshes with ``m <= target_faces`` are returned unchanged.
        3000 keeps the horse's tail, ears and hoofs (max distance of fine vertices to the coarse
        surface 0.21% of the bbox diagonal; 0.27% at 2000, 0.16% at 5000).
    progress : callable ``(frames_done, T) -> None``, optional
        Called after each frame is placed.
    agg : float, default ``DEFAULT_AGG``
        fast-simplification's aggressiveness (lower = more careful, may miss the target).
    positions : {"embed", "replay", "survivor"}, default "embed"
        How coarse vertices follow the animation; see the module docstring.

    Returns
    -------
    CoarseAnimation

    Raises
    ------
    InputError
        Bad arrays or arguments.
    SimplificationError
        Replay gave different connectivities, no face survived cleaning, or positions are not finite.

    Notes
    -----
    The inputs are never modified. Faces of the coarse mesh that repeat a vertex, have zero area
    in the coarse reference (``nearrigid.constants.DEGENERATE_AREA_RTOL``) or repeat another
    face's vertex set are dropped, then vertices no face uses.
    """
    X = _validate.as_frames(frames, min_frames=1)
    F = _validate.as_faces(faces, X.shape[1])
    if isinstance(target_faces, bool) or not isinstance(target_faces, (int, np.integer)) or target_faces < 4:
        raise _validate.InputError(f"target_faces: expected an integer >= 4, got {target_faces!r}")
    if positions not in POSITION_MODES:
        raise _validate.InputError(f"positions: expected one of {POSITION_MODES}, got {positions!r}")
    if not np.isfinite(agg) or agg <= 0:
        raise _validate.InputError(f"agg: expected a positive number, got {agg!r}")
    T, n = X.shape[:2]

    if len(F) <= target_faces:
        log.info("mesh has %d faces <= target %d: not simplified", len(F), target_faces)
        if progress is not None:
            progress(T, T)
        # Copies, so that the record never aliases the caller's arrays.
        return CoarseAnimation(
            frames=X.copy(), faces=F.copy(), vertex_map=np.arange(n, dtype=np.int64),
            collapses=np.empty((0, 2), dtype=np.int64), simplified=False, positions=positions,
        )

    from . import replay

    if progress is not None:  # the bar is drawn while the collapses are found (seconds on 1M faces)
        progress(0, T)
    simp_points, simp_faces, collapses, jittered = _decimate(X[0], F, int(target_faces), float(agg))
    # Replay gives the original -> coarse vertex map that simplify does not return.
    ref_points, coarse_faces, vertex_map = replay.replay_collapses(X[0], F, collapses)
    coarse_faces = np.asarray(coarse_faces, dtype=np.int64)
    vertex_map = np.asarray(vertex_map, dtype=np.int64)
    nc = len(ref_points)
    # Replay works in float32; simplify's own float64 output is the same mesh, vertex for vertex,
    # whenever the faces agree (checked on horse, lion, camel at 1k-5k faces), so prefer it. After
    # the jitter replay re-solves quadrics of the exactly flat patches, singular but for round-off
    # (a vertex 8 diagonals off on the midpoint x3 horse): the simplifier's points, on the jittered
    # surface, are the ones to keep.
    diag = float(np.linalg.norm(np.ptp(X[0], axis=0)))
    ref = _coarse_reference(simp_points, simp_faces, ref_points, coarse_faces, jittered, diag)
    log.info("simplified %d -> %d faces (target %d, agg %g, %d collapses%s)", len(F), len(coarse_faces), target_faces, agg,
             len(collapses), ", jittered reference" if jittered else "")
    if len(coarse_faces) > 2 * target_faces:
        log.warning("fast-simplification stopped at %d faces for a target of %d (flat or degenerate regions "
                    "block further collapses); the segmentation will run on the larger mesh", len(coarse_faces), target_faces)

    Y, anchor_faces, anchor_coords = _coarse_frames(positions, X, F, (ref, ref_points), collapses, vertex_map,
                                                    coarse_faces, diag, progress)
    if not np.all(np.isfinite(Y)):
        t = int(np.argwhere(~np.isfinite(Y))[0, 0])
        raise SimplificationError(f"coarse positions are not finite (first at frame {t}, positions={positions!r})")

    used, new_index, coarse_faces, vertex_map = _cleaned(Y[0], coarse_faces, vertex_map, target_faces)
    if anchor_faces is not None:
        anchor_faces, anchor_coords = anchor_faces[used], anchor_coords[used]
    return CoarseAnimation(
        frames=np.ascontiguousarray(Y[:, used]),
        faces=np.ascontiguousarray(new_index[coarse_faces]),
        vertex_map=vertex_map,
        collapses=collapses,
        simplified=True,
        positions=positions,
        anchor_faces=anchor_faces,
        anchor_coords=anchor_coords,
        jittered=jittered,
    )


def _coarse_reference(simp_points, simp_faces, ref_points, coarse_faces, jittered: bool, diag: float) -> np.ndarray:
    """The coarse reference pose: the simplifier's float64 points where they agree with replay's, else replay's."""
    ref = np.asarray(ref_points, dtype=np.float64)
    if np.array_equal(simp_faces, coarse_faces) and np.shape(simp_points) == ref.shape \
            and (jittered or np.abs(simp_points - ref).max() <= 1e-4 * diag):
        return np.asarray(simp_points, dtype=np.float64)
    log.info("simplify and replay disagree on the coarse reference; using replay's float32 positions")
    return ref


def _coarse_frames(positions: str, X, F, refs: tuple, collapses, vertex_map, coarse_faces, diag: float, progress):
    """Coarse positions ``(T, nc, 3)`` of every frame by ``positions`` (embed / replay / survivor), and the anchors.

    ``refs = (ref, ref_points)``: the coarse reference pose kept and replay's own float32 one.
    """
    import fast_simplification

    ref, ref_points = refs
    T, n = X.shape[0], X.shape[1]
    nc = len(ref_points)
    anchor_faces = anchor_coords = None
    if progress is not None and positions != "survivor":
        progress(1, T)
    if positions == "embed":
        anchor_faces, anchor_coords = _anchor(ref, X[0], F)
        Y = np.empty((T, nc, 3))
        Y[0] = ref  # the embedding reproduces it up to round-off; keep the exact values
        for t in range(1, T):
            Y[t] = _evaluate_anchor(X[t], F, anchor_faces, anchor_coords)
            if progress is not None:
                progress(t + 1, T)
    elif positions == "replay":
        rep = _survivors(collapses, vertex_map, n, nc)
        Y = np.empty((T, nc, 3))
        Y[0] = ref_points  # replay's own, so that every frame comes from the same computation
        for t in range(1, T):
            pts, tri, _ = fast_simplification.replay_simplification(X[t].copy(), F.copy(), collapses.copy())
            if pts.shape != (nc, 3) or not np.array_equal(tri, coarse_faces):
                raise SimplificationError(
                    f"replaying the reference collapses on frame {t} gave a different coarse mesh "
                    f"({len(pts)} vertices / {len(tri)} faces, reference {nc} / {len(coarse_faces)}); "
                    "the frames do not share one connectivity"
                )
            Y[t] = pts
            stray = np.linalg.norm(Y[t] - X[t, rep], axis=1).max()
            if not stray <= 0.1 * diag:
                log.warning("replay put a coarse vertex of frame %d %.3g from its surviving original vertex (%.1f%% of the diagonal)", t, stray, 100 * stray / diag)
            if progress is not None:
                progress(t + 1, T)
    else:
        Y = X[:, _survivors(collapses, vertex_map, n, nc)]
        if progress is not None:
            progress(T, T)

    return Y, anchor_faces, anchor_coords


def _cleaned(Y0, coarse_faces, vertex_map, target_faces: int):
    """Degenerate / duplicate coarse faces and unreferenced coarse vertices dropped.

    Returns the kept vertices ``used (nc,) bool``, their new index, the renumbered-to-be faces
    and the original -> coarse vertex map in the new numbering.
    """
    keep_faces = _clean_faces(Y0, coarse_faces)
    if not keep_faces.any():
        raise SimplificationError(f"no non-degenerate coarse face left (target {target_faces}, {len(coarse_faces)} before cleaning)")
    coarse_faces = coarse_faces[keep_faces]
    used = np.zeros(len(Y0), dtype=bool)
    used[coarse_faces] = True
    new_index = np.full(len(Y0), -1, dtype=np.int64)
    new_index[used] = np.arange(int(used.sum()))
    if (~keep_faces).any() or (~used).any():
        log.info("dropped %d degenerate/duplicate coarse faces and %d unreferenced vertices", int((~keep_faces).sum()), int((~used).sum()))
    vertex_map = np.where(vertex_map >= 0, new_index[np.maximum(vertex_map, 0)], -1)
    return used, new_index, coarse_faces, vertex_map


def _decimate(V: np.ndarray, F: np.ndarray, target_faces: int, agg: float):
    """fast-simplification of ``(V, F)``, once more on a jittered copy of ``V`` if it stops above the target.

    Returns the points ``(nc, 3)``, faces ``(mc, 3) int64`` and collapses ``(k, 2) int64`` of the
    call with fewer faces, and whether that was the jittered one.
    """
    first = _simplify(V, F, target_faces, agg)
    if len(first[1]) <= target_faces:
        return (*first, False)
    log.info("fast-simplification stopped at %d faces for a target of %d: again on a tangentially jittered reference",
             len(first[1]), target_faces)
    second = _simplify(_tangential_jitter(V, F, STALL_JITTER), F, target_faces, agg)
    return (*second, True) if len(second[1]) < len(first[1]) else (*first, False)


def _simplify(V, F, target_faces: int, agg: float):
    import fast_simplification

    # The bindings refuse read-only arrays: private copies, which also keep the caller's arrays
    # out of reach of the C++ side.
    points, tri, collapses = fast_simplification.simplify(V.copy(), F.copy(), target_count=target_faces, agg=agg,
                                                          return_collapses=True)
    return (np.asarray(points, dtype=np.float64), np.asarray(tri, dtype=np.int64),
            np.ascontiguousarray(np.asarray(collapses, dtype=np.int64).reshape(-1, 2)))


def _tangential_jitter(V: np.ndarray, F: np.ndarray, fraction: float) -> np.ndarray:
    """``V`` with every vertex moved in its tangent plane by up to ``fraction`` of its longest edge (seeded)."""
    import igl

    normals = np.nan_to_num(np.asarray(igl.per_vertex_normals(V, F), dtype=np.float64))
    edges = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    length = np.linalg.norm(V[edges[:, 0]] - V[edges[:, 1]], axis=1)
    longest = np.zeros(len(V))
    np.maximum.at(longest, edges[:, 0], length)
    np.maximum.at(longest, edges[:, 1], length)
    rng = np.random.default_rng(0)
    d = rng.normal(size=V.shape)
    d -= np.einsum("va,va->v", d, normals)[:, None] * normals
    d /= np.maximum(np.linalg.norm(d, axis=1), np.finfo(np.float64).tiny)[:, None]
    return V + (fraction * longest * rng.uniform(size=len(V)))[:, None] * d


def _clean_faces(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Mask of faces to keep: distinct indices, non-zero area, first of each vertex set."""
    keep = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])
    keep &= ~degenerate_faces(V, F)
    # Two faces on the same three vertices (either orientation) are a fold or a double cover.
    _, first = np.unique(np.sort(F, axis=1), axis=0, return_index=True)
    is_first = np.zeros(len(F), dtype=bool)
    is_first[first] = True
    return keep & is_first


def _survivors(collapses: np.ndarray, vertex_map: np.ndarray, n: int, nc: int) -> np.ndarray:
    """Original vertex standing for each coarse vertex: one that was never collapsed away."""
    collapsed = np.zeros(n, dtype=bool)
    collapsed[collapses[:, 1]] = True
    alive = np.flatnonzero(~collapsed & (vertex_map >= 0))
    rep = np.full(nc, -1, dtype=np.int64)
    # Replay can merge an isolated survivor into another coarse vertex; any survivor will do.
    rep[vertex_map[alive]] = alive
    if (rep < 0).any():
        raise SimplificationError(f"{int((rep < 0).sum())} coarse vertices have no surviving original vertex")
    return rep


def _face_frames(V: np.ndarray, F: np.ndarray):
    """Columns ``[v2 - v1, v3 - v1, unit normal]`` per face, ``(k, 3, 3)``, and ``v1``."""
    v1 = V[F[:, 0]]
    e1 = V[F[:, 1]] - v1
    e2 = V[F[:, 2]] - v1
    nrm = np.cross(e1, e2)
    length = np.linalg.norm(nrm, axis=1, keepdims=True)
    # A face that collapses in some frame keeps a zero normal instead of a NaN.
    nrm = nrm / np.maximum(length, np.finfo(np.float64).tiny)
    return np.stack([e1, e2, nrm], axis=2), v1


def _anchor(P: np.ndarray, V: np.ndarray, F: np.ndarray):
    """Closest non-degenerate fine face of each point and the point's affine coordinates on it."""
    from .closest_faces import closest_faces

    good = np.flatnonzero(~degenerate_faces(V, F))
    if good.size == 0:
        raise SimplificationError("every fine reference face has zero area: nothing to attach the coarse mesh to")
    Fg = np.ascontiguousarray(F[good])
    idx, closest = closest_faces(P, V, Fg)
    idx = _canonical_ties(Fg, idx, _barycentric(V, Fg[idx], closest), len(V))
    anchor_faces = good[idx]
    E, v1 = _face_frames(V, F[anchor_faces])
    coords = np.linalg.solve(E, (P - v1)[:, :, None])[:, :, 0]
    return anchor_faces, coords


def _barycentric(V: np.ndarray, F: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Barycentric coordinates ``(k, 3)`` of points ``Q`` lying on faces ``F``."""
    E, v1 = _face_frames(V, F)
    x = np.linalg.solve(E, (Q - v1)[:, :, None])[:, :, 0]
    return np.stack([1.0 - x[:, 0] - x[:, 1], x[:, 0], x[:, 1]], axis=1)


def _canonical_ties(F: np.ndarray, idx: np.ndarray, bary: np.ndarray, n: int, tol: float = 1e-7) -> np.ndarray:
    """Replace the closest face by the lowest-index face sharing the closest vertex or edge.

    A closest point on a fine vertex or edge is equally close to every face around it, and which
    one the BVH reports depends on round-off (a rotated copy of the mesh picks differently). The
    faces extrapolate differently once the fine mesh bends, so an arbitrary pick would make the
    coarse animation depend on the mesh's placement; the lowest index makes it rigid-equivariant.
    """
    m = len(F)
    on = bary > tol  # corners the closest point does not sit on have barycentric ~0
    n_on = on.sum(axis=1)
    out, flat = idx.copy(), F.ravel()
    # Only the faces at the asked vertices (a mask over the corners) are visited, not all of a 1M-face mesh.
    at_vertex = np.flatnonzero(n_on == 1)
    if at_vertex.size:
        vertex = F[idx[at_vertex], np.argmax(on[at_vertex], axis=1)]
        asked = np.zeros(n, dtype=bool)
        asked[vertex] = True
        hit = np.flatnonzero(asked[flat])
        first_face = np.full(n, m, dtype=np.int64)
        np.minimum.at(first_face, flat[hit], hit // 3)
        out[at_vertex] = first_face[vertex]
    at_edge = np.flatnonzero(n_on == 2)
    if at_edge.size:  # edge k of a face is the one opposite corner k; one int64 key per edge (sorted ends)
        corner, tri = np.argmin(on[at_edge], axis=1), F[idx[at_edge]]
        rows = np.arange(len(at_edge))
        ends = np.sort(np.stack([tri[rows, (corner + 1) % 3], tri[rows, (corner + 2) % 3]], axis=1), axis=1)
        key = ends[:, 0] * np.int64(n) + ends[:, 1]
        asked_keys, asked = np.unique(key), np.zeros(n, dtype=bool)
        asked[ends.ravel()] = True
        near = np.flatnonzero(asked[F].sum(axis=1) >= 2)  # faces with two corners at asked ends
        first_face = np.full(len(asked_keys), m, dtype=np.int64)
        for a, b in ((1, 2), (2, 0), (0, 1)):
            k = np.minimum(F[near, a], F[near, b]) * np.int64(n) + np.maximum(F[near, a], F[near, b])
            pos = np.minimum(np.searchsorted(asked_keys, k), len(asked_keys) - 1)
            match = asked_keys[pos] == k
            np.minimum.at(first_face, pos[match], near[match])
        out[at_edge] = first_face[np.searchsorted(asked_keys, key)]
    return out


def _evaluate_anchor(V: np.ndarray, F: np.ndarray, anchor_faces: np.ndarray, coords: np.ndarray) -> np.ndarray:
    E, v1 = _face_frames(V, F[anchor_faces])
    return v1 + np.matmul(E, coords[:, :, None])[:, :, 0]
