"""``closest_faces()``: libigl's closest face of a few points on a large mesh, its tree built on the faces near them.

``igl.point_mesh_squared_distance`` builds an AABB tree over every face it is given: 1.4-1.8 s of
the 1.08M-face simplification for the 1.5k coarse vertices placed on it. Only faces whose
bounding box comes within ``d`` of a point can hold its closest point, ``d`` the point's distance
to some corner (the surface is at most that far). A grid of cells as large as the largest face
box finds them: each face is filed under the cell of its box's lower corner, so a box meeting
``[p - d, p + d]`` is filed at most one cell below ``p - d`` and no higher than ``p + d``. The
tree is then built on those faces alone: the same closest face and point whenever one face is
closest; among faces exactly as close (a point closest to a shared vertex or edge) the tree's
order picks, as it did on the whole mesh, and the caller's tie rule decides
(``pipeline.coarse._canonical_ties``). Where the grid would not pay (few faces, a face as large
as the mesh, points far from the surface) the whole mesh is used.
"""

from __future__ import annotations

import numpy as np

#: The grid is used only on meshes of at least this many faces (below, the tree costs nothing).
MIN_FACES = 20_000
#: ... and only while the (point, face) pairs it tests stay under this many per face.
MAX_PAIRS_PER_FACE = 4
#: ... and while at most this many points have no face filed near them (each then scans every vertex).
MAX_LONE_POINTS = 64


def closest_faces(P: np.ndarray, V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The closest face of every point and the closest point on it (``igl.point_mesh_squared_distance``'s).

    Parameters
    ----------
    P : (k, 3) float64
    V : (n, 3) float64
    F : (m, 3) int64

    Returns
    -------
    faces : (k,) int64
        Index into ``F``.
    closest : (k, 3) float64
    """
    import igl

    near = _near_faces(P, V, F) if len(F) >= MIN_FACES and len(P) else None
    if near is None:
        _, idx, closest = igl.point_mesh_squared_distance(P, V, F)
        return np.asarray(idx, dtype=np.int64), closest
    _, idx, closest = igl.point_mesh_squared_distance(P, V, np.ascontiguousarray(F[near]))
    return near[np.asarray(idx, dtype=np.int64)], closest


def _near_faces(P, V, F) -> np.ndarray | None:
    """Sorted faces whose box comes within each point's corner distance of it (module docstring), or None."""
    Vt = np.ascontiguousarray(V.T)
    lo, hi = np.empty((3, len(F))), np.empty((3, len(F)))
    for k in range(3):  # coordinate rows: gathers from 4 MB rows, no (m, 3, 3) reductions
        x = [Vt[k][F[:, c]] for c in range(3)]
        np.minimum(np.minimum(x[0], x[1]), x[2], out=lo[k])
        np.maximum(np.maximum(x[0], x[1]), x[2], out=hi[k])
    h = float(np.max(hi - lo))
    if not (h > 0 and np.isfinite(h)):
        return None
    origin = lo.min(axis=1)
    cell = np.floor((lo.T - origin) / h).astype(np.int64)
    dims = cell.max(axis=0) + 1
    keys = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(keys)
    grid, cap = (keys[order], order, dims), MAX_PAIRS_PER_FACE * len(F)
    q = np.floor((P - origin) / h).astype(np.int64)
    # The first corner of any face filed at or one below the point's cell bounds its distance to the surface.
    pairs = _pairs(grid, q - 1, q, cap)
    if pairs is None:
        return None
    p, f = pairs
    d2 = np.full(len(P), np.inf)
    np.minimum.at(d2, p, sum((Vt[k][F[f, 0]] - P[p, k]) ** 2 for k in range(3)))
    lone = np.flatnonzero(np.isinf(d2))  # no face filed there: the nearest corner of all, for a few
    if len(lone) > MAX_LONE_POINTS:
        return None
    used = V[np.flatnonzero(np.bincount(F.reshape(-1), minlength=len(V)))] if len(lone) else None
    for i in lone:
        d2[i] = np.min(np.sum((used - P[i]) ** 2, axis=1))
    d = np.sqrt(d2) * (1 + 1e-9) + np.finfo(np.float64).tiny  # round-off margin: a larger set is harmless
    if not np.all(d < h):
        return None
    pairs = _pairs(grid, np.floor((P - d[:, None] - origin) / h).astype(np.int64) - 1,
                   np.floor((P + d[:, None] - origin) / h).astype(np.int64), cap)
    if pairs is None:
        return None
    p, f = pairs
    gap2 = sum(np.maximum(np.maximum(lo[k][f] - P[p, k], P[p, k] - hi[k][f]), 0.0) ** 2 for k in range(3))
    near = np.zeros(len(F), dtype=bool)
    near[f[gap2 <= d[p] ** 2]] = True
    return np.flatnonzero(near)


def _pairs(grid, first, last, cap: int):
    """``(point, face)`` for every face filed in the cells ``first .. last`` (per axis, at most 4) of each point, or None above ``cap``."""
    sorted_keys, order, dims = grid
    offsets = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    cells = first[:, None, :] + offsets[None]  # (k, 64, 3)
    ok = np.all((cells <= last[:, None, :]) & (cells >= 0) & (cells < dims), axis=2)
    point = np.nonzero(ok)[0]
    c = cells[ok]
    keys = (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]
    start = np.searchsorted(sorted_keys, keys, "left")
    counts = np.searchsorted(sorted_keys, keys, "right") - start
    total = int(counts.sum())
    if total > cap:
        return None
    begin = np.cumsum(counts) - counts
    at = np.arange(total) - np.repeat(begin, counts) + np.repeat(start, counts)
    return np.repeat(point, counts), order[at]
