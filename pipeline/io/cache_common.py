"""What the Alembic and USD cache readers share: the problem they raise, the mesh choice, world space.

Imported by :mod:`pipeline.io.alembic_cache` and :mod:`pipeline.io.usd_cache` in the reading child
(:mod:`pipeline.io.cache_child`): numpy only.
"""

from __future__ import annotations

import numpy as np


class CacheProblem(Exception):
    """The file (or the mesh asked for) cannot be read as an animation; the message says why."""


def choose_mesh(candidates: list[tuple[str, bool]], requested: str | None) -> str:
    """The mesh to read: ``requested``, else the one animated candidate, else the only one.

    Parameters
    ----------
    candidates : list of (path, animated)
        Every polygon mesh in the file, by its path inside the file.
    requested : str or None
        ``--mesh``: a path from ``candidates``.
    """
    paths = [p for p, _ in candidates]
    listing = ", ".join(paths[:8]) + (f" ... ({len(paths)} meshes)" if len(paths) > 8 else "")
    if not paths:
        raise CacheProblem("no polygon mesh in this file")
    if requested is not None:
        if requested not in paths:
            raise CacheProblem(f"no mesh {requested!r} here; its meshes are: {listing}")
        return requested
    if len(paths) == 1:
        return paths[0]
    animated = [p for p, moving in candidates if moving]
    if len(animated) == 1:
        return animated[0]
    which = "animated meshes" if animated else "meshes, none animated"
    shown = ", ".join(animated[:8]) if animated else listing
    raise CacheProblem(f"{len(animated) or len(paths)} {which}: {shown}; pick one with --mesh PATH")


def world_points(P, M) -> np.ndarray:
    """``(n, 3)`` float64 points ``P`` moved by the row-vector 4x4 matrix ``M`` (Imath's and Gf's convention)."""
    M = np.asarray(M, dtype=np.float64)
    X = np.asarray(P, dtype=np.float64)
    if not np.array_equal(M, np.eye(4)):
        X = X @ M[:3, :3] + M[3, :3]
    return np.ascontiguousarray(X)
