"""Voxels to a closed 2-manifold triangle surface: the repair, the boundary quads as triangles, Taubin smoothing.

The synthetic animations (:mod:`nearrigid.testing.synthetic`) rasterise their bones' boxes and
take the boundary of the occupied cells as their mesh.
"""

from __future__ import annotations

import functools

import numpy as np
import scipy.ndimage as ndi
import scipy.sparse as sp

_TAUBIN_LAMBDA, _TAUBIN_MU = 0.5, -0.53


@functools.lru_cache(maxsize=1)
def _critical_table() -> np.ndarray:
    """``bad[code]`` for the 256 occupancy patterns of the 8 cells around a grid vertex.

    A union of cubes has a 2-manifold boundary iff, around every grid vertex, the occupied cells
    and the empty cells are each face-connected inside the 2x2x2 block (well-composedness); this
    excludes cells meeting only along an edge or at a corner, and their complements.
    """
    nbrs = [[c ^ (1 << d) for d in range(3)] for c in range(8)]

    def connected(cells):
        if len(cells) <= 1:
            return True
        seen, stack = {cells[0]}, [cells[0]]
        while stack:
            for nb in nbrs[stack.pop()]:
                if nb in cells and nb not in seen:
                    seen.add(nb)
                    stack.append(nb)
        return len(seen) == len(cells)

    bad = np.zeros(256, dtype=bool)
    for code in range(256):
        full = [c for c in range(8) if code >> c & 1]
        empty = [c for c in range(8) if not code >> c & 1]
        bad[code] = not (connected(full) and connected(empty))
    return bad


def _block_codes(occ: np.ndarray) -> np.ndarray:
    """8-bit pattern of the cells around every vertex of the (padded) cell grid."""
    Q = np.pad(occ, 1)
    X, Y, Z = occ.shape
    code = np.zeros((X + 1, Y + 1, Z + 1), dtype=np.uint8)
    for c in range(8):
        a, b, d = c >> 2 & 1, c >> 1 & 1, c & 1
        code |= Q[a:a + X + 1, b:b + Y + 1, d:d + Z + 1].astype(np.uint8) << c
    return code


def repair_occupancy(occ: np.ndarray, max_rounds: int = 100) -> np.ndarray:
    """Smallest-effort fill that leaves one solid, cavity-free, well-composed component.

    ``occ`` must have at least two empty layers on every side.
    """
    occ = occ.copy()
    bad_table = _critical_table()
    for _ in range(max_rounds):
        lab, n = ndi.label(occ)
        if n == 0:
            raise ValueError("voxel grid: expected at least one occupied cell, got none")
        occ = lab == 1 + np.argmax(np.bincount(lab.ravel())[1:])
        empty_lab, _ = ndi.label(~occ)
        occ |= empty_lab != empty_lab[0, 0, 0]  # fill enclosed cavities
        bad = bad_table[_block_codes(occ)]
        if not bad.any():
            return occ
        # Vertex (i, j, k) is surrounded by cells i-1..i, j-1..j, k-1..k: fill the whole block.
        i, j, k = np.nonzero(bad)
        for c in range(8):
            occ[i - 1 + (c >> 2 & 1), j - 1 + (c >> 1 & 1), k - 1 + (c & 1)] = True
    raise RuntimeError("voxel repair did not converge")  # cannot happen: fills only grow


def boundary_triangles(occ: np.ndarray):
    """Boundary of ``occ`` (with empty border) as grid-vertex coordinates and triangles.

    Returns ``ijk (n, 3) int64`` (vertex at grid corner ``ijk`` = lower corner of cell ``ijk``)
    and outward-oriented ``faces (m, 3) int64``.
    """
    shape = np.array(occ.shape) + 1
    quads = []
    for d in range(3):
        u, v = (d + 1) % 3, (d + 2) % 3
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[d], hi[d] = slice(None, -1), slice(1, None)
        a, b = occ[tuple(lo)], occ[tuple(hi)]
        eu, ev = np.eye(3, dtype=np.int64)[u], np.eye(3, dtype=np.int64)[v]
        for mask, outward in ((a & ~b, True), (~a & b, False)):
            p = np.argwhere(mask)
            p[:, d] += 1  # the plane between cell index and index + 1
            # (d, u, v) is cyclic, so e_u x e_v = e_d: this order has the +d normal.
            q = np.stack([p, p + eu, p + eu + ev, p + ev], axis=1)
            quads.append(q if outward else q[:, ::-1])
    q = np.concatenate(quads)  # (nq, 4, 3)
    lin = np.ravel_multi_index(q.reshape(-1, 3).T, shape)
    uniq, inv = np.unique(lin, return_inverse=True)
    ijk = np.stack(np.unravel_index(uniq, shape), axis=1).astype(np.int64)
    qi = inv.reshape(-1, 4)
    # Alternate the diagonal in a checkerboard so smoothing has no preferred direction.
    odd = (q[:, 0].sum(axis=1) % 2).astype(bool)
    t0 = np.where(odd[:, None], qi[:, [0, 1, 3]], qi[:, [0, 1, 2]])
    t1 = np.where(odd[:, None], qi[:, [1, 2, 3]], qi[:, [0, 2, 3]])
    faces = np.stack([t0, t1], axis=1).reshape(-1, 3)
    return ijk, faces.astype(np.int64)


def umbrella_operator(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """Row-stochastic uniform vertex-neighbour averaging matrix."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    A = ((A + A.T) > 0).astype(np.float64)
    deg = np.asarray(A.sum(axis=1)).ravel()
    return sp.diags(1.0 / deg) @ A


def taubin_smooth(V: np.ndarray, faces: np.ndarray, iterations: int) -> np.ndarray:
    W = umbrella_operator(faces, len(V))
    V = V.copy()
    for _ in range(iterations):
        for step in (_TAUBIN_LAMBDA, _TAUBIN_MU):
            V = V + step * (W @ V - V)
    return V


def voxel_surface(occupied, cell_size: float = 1.0, smoothing: int = 0):
    """Closed manifold triangle surface of a voxel set.

    Parameters
    ----------
    occupied : (X, Y, Z) bool
        Occupied cells; cell ``(i, j, k)`` spans ``[i, i+1] x [j, j+1] x [k, k+1]`` times
        ``cell_size``. Not modified.
    cell_size : float
    smoothing : int
        Taubin smoothing iterations applied to the vertices (0 keeps the stair-case).

    Returns
    -------
    V : (n, 3) float64
    F : (m, 3) int64
        Outward-oriented, every edge shared by exactly two faces, one connected component.

    Notes
    -----
    Before extraction only the largest face-connected component is kept, enclosed cavities are
    filled and every 2x2x2 block whose occupied or empty cells are not face-connected (cells
    touching only along an edge or a corner) is filled, until none is left.
    """
    occ = np.asarray(occupied)
    if occ.ndim != 3:
        raise ValueError(f"occupied: expected a 3-D boolean grid, got shape {occ.shape}")
    occ = repair_occupancy(np.pad(occ.astype(bool), 2))
    ijk, F = boundary_triangles(occ)
    V = (ijk - 2).astype(np.float64) * float(cell_size)
    return taubin_smooth(V, F, smoothing) if smoothing else V, F
