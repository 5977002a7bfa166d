"""``replay_collapses()``: fast-simplification's replay of recorded collapses, its set-up in one pass.

``fast_simplification.replay_simplification`` starts by finding the vertices some triangle uses
with ``np.unique`` over every corner: on 1.08M faces a hash of 3.2M indices, about as long as the
replay itself (0.8-1.2 s of its 1.4-3 s on the 2-core machine, loaded). The connectivity here is
checked already (:func:`nearrigid.validate.as_faces`: indices in ``0..n-1``), so one
``np.bincount`` finds the same vertices. The rest is the library's own steps on the library's own
compiled kernels, in its order, so the result is the same arrays (``tests/test_replay.py`` holds
it to the library's on meshes with and without unreferenced vertices).
"""

from __future__ import annotations

import numpy as np


#: The library's private compiled steps used here; a release without one of them gets its public function.
_PRIVATE_STEPS = ("load_int64", "replay", "return_points", "compute_indice_mapping", "clean_triangles_and_edges")


def _private_steps():
    """fast-simplification's compiled ``_replay`` module if it has every step used here, else ``None``."""
    try:
        from fast_simplification import _replay
        from fast_simplification.replay import _map_isolated_points  # noqa: F401 (used by _merged_isolated)
    except ImportError:
        return None
    return _replay if all(hasattr(_replay, name) for name in _PRIVATE_STEPS) else None


def replay_collapses(points: np.ndarray, triangles: np.ndarray, collapses: np.ndarray):
    """The result of ``fast_simplification.replay_simplification(points, triangles, collapses)``.

    Parameters
    ----------
    points : (n, 3) float64
    triangles : (m, 3) int64
        Indices in ``0..n-1`` (checked by the caller).
    collapses : (k, 2) int64
        ``fast_simplification.simplify(..., return_collapses=True)``'s record for this mesh.

    Returns
    -------
    points : (nc, 3) float32
        The decimated points.
    triangles : (mc, 3) int64
    vertex_map : (n,) int64
        Original vertex -> decimated vertex, ``-1`` for a vertex no triangle uses.

    Notes
    -----
    The inputs are copied (the compiled side takes writable arrays and keeps none of ours). A
    fast-simplification release without these private steps gets its public function instead.
    """
    _replay = _private_steps()
    if _replay is None:
        import fast_simplification

        return fast_simplification.replay_simplification(np.array(points), np.array(triangles, dtype=np.int64),
                                                         np.array(collapses))
    points = np.array(points, order="C")
    triangles = np.array(triangles, dtype=np.int64, order="C")
    collapses = np.array(collapses, order="C")
    n_full = points.shape[0]
    referenced = np.bincount(triangles.reshape(-1), minlength=n_full) > 0
    kept = None
    if not referenced.all():  # the library's renumbering of the used vertices (its issue #60)
        kept = np.flatnonzero(referenced)
        old_to_new = np.full(n_full, -1, dtype=np.int64)
        old_to_new[kept] = np.arange(kept.shape[0])
        points = np.ascontiguousarray(points[kept])
        triangles = np.ascontiguousarray(old_to_new[triangles])
        if collapses.size:
            remapped = old_to_new[collapses]
            if (remapped < 0).any():
                raise ValueError("the collapses name a vertex no triangle uses: they are not this mesh's")
            collapses = np.ascontiguousarray(remapped.astype(np.int32, copy=False))
    _replay.load_int64(points.shape[0], triangles.shape[0], collapses.shape[0], points, triangles, collapses)
    _replay.replay()
    dec_points = _replay.return_points()
    index_map = _replay.compute_indice_mapping(collapses, len(points))
    dec_points, dec_triangles, index_map = _merged_isolated(dec_points, index_map[triangles], index_map)
    if kept is not None:
        full = np.full(n_full, -1, dtype=index_map.dtype)
        full[kept] = index_map
        index_map = full
    return dec_points, dec_triangles, index_map


def _merged_isolated(dec_points, mapped_triangles, index_map):
    """The library's last step: points left on edges only merged into triangles' points, outliers dropped."""
    from fast_simplification import _replay
    from fast_simplification.replay import _map_isolated_points

    dec_edges, dec_triangles = _replay.clean_triangles_and_edges(mapped_triangles)
    mapping, to_merge, outliers = _map_isolated_points(dec_points, dec_edges, dec_triangles, return_outliers=True)
    dec_triangles = mapping[dec_triangles]
    index_map = mapping[index_map]
    renumber = np.arange(dec_points.shape[0])
    for ip in np.sort(np.union1d(to_merge, outliers))[::-1]:  # a few coarse points, if any
        dec_points = np.delete(dec_points, ip, axis=0)
        renumber[ip:] -= 1
    return dec_points, renumber[dec_triangles], renumber[index_map]
