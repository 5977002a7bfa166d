"""The one place that checks and converts arrays at the public boundary.

Conventions (libigl's, fixed once here so nothing copies silently further in):
``frames (T, n, 3) float64`` C-contiguous, ``faces (m, 3) int64``, ``labels (m,) int64``.
Every check raises :class:`InputError` (a ``ValueError``) saying what was expected and what came.
"""

from __future__ import annotations

import numpy as np


class InputError(ValueError):
    """Bad input: wrong shape, type or values. The message says what was expected and what came."""


def as_frames(frames, name: str = "frames", min_frames: int = 2) -> np.ndarray:
    """Return ``frames`` as a ``(T, n, 3)`` float64 C-contiguous array (a copy only if needed)."""
    try:
        arr = np.asarray(frames)
    except (TypeError, ValueError) as exc:  # ragged lists
        raise InputError(f"{name}: expected a (T, n, 3) array of floats, got {type(frames).__name__} ({exc})") from None
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise InputError(f"{name}: expected shape (T, n, 3), got {arr.shape}")
    if arr.shape[0] < min_frames:
        raise InputError(f"{name}: expected at least {min_frames} frames (the reference pose and a deformed one), got {arr.shape[0]}")
    if arr.shape[1] < 3:
        raise InputError(f"{name}: expected at least 3 vertices, got {arr.shape[1]}")
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise InputError(f"{name}: expected real numbers, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    # One pass and no (T, n, 3) mask: a NaN or inf makes the sum non-finite. Only when it is (or
    # finite values overflow it, beyond 1e300) are the coordinates checked one by one.
    with np.errstate(over="ignore", invalid="ignore"):
        finite = np.isfinite(arr.sum())
    bad = None if finite else ~np.isfinite(arr)
    if bad is not None and bad.any():
        t, v, _ = np.argwhere(bad)[0]
        raise InputError(f"{name}: expected finite coordinates, got NaN/inf ({int(bad.any(axis=2).sum())} vertices; first at frame {t}, vertex {v})")
    return arr


def as_vertices(V, name: str = "V") -> np.ndarray:
    """Return ``V`` as an ``(n, 3)`` float64 C-contiguous array of finite values."""
    arr = np.asarray(V)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"{name}: expected shape (n, 3), got {arr.shape}")
    return as_frames(arr[None], name=name, min_frames=1)[0]


def as_faces(faces, n_vertices: int, name: str = "faces") -> np.ndarray:
    """Return ``faces`` as an ``(m, 3)`` int64 C-contiguous array indexing ``0..n_vertices-1``."""
    arr = np.asarray(faces)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"{name}: expected triangles of shape (m, 3), got {arr.shape}")
    if arr.shape[0] == 0:
        raise InputError(f"{name}: expected at least one triangle, got 0")
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
            raise InputError(f"{name}: expected integer vertex indices, got non-integer floats")
    elif not np.issubdtype(arr.dtype, np.integer):
        raise InputError(f"{name}: expected integer vertex indices, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=np.int64)
    lo, hi = int(arr.min()), int(arr.max())
    if lo < 0 or hi >= n_vertices:
        raise InputError(f"{name}: expected vertex indices in [0, {n_vertices - 1}], got range [{lo}, {hi}]")
    return arr


def as_labels(labels, n_faces: int, name: str = "labels") -> np.ndarray:
    """Return ``labels`` as ``(m,)`` int64, renumbered to ``0..K-1`` in order of first appearance."""
    arr = np.asarray(labels)
    if arr.shape != (n_faces,):
        raise InputError(f"{name}: expected shape ({n_faces},), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        if np.issubdtype(arr.dtype, np.floating) and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)):
            arr = arr.astype(np.int64)
        else:
            raise InputError(f"{name}: expected integer part labels, got dtype {arr.dtype}")
    return compact_labels(arr)


def as_part_labels(labels, n_faces: int, name: str = "labels") -> np.ndarray:
    """Return ``labels`` as ``(m,)`` int64 keeping their numbers, which must be ``0..K-1``, each used.

    For arrays indexed by part next to the labels (rigid motions, joints): renumbering would
    silently pair a part with another part's motion.
    """
    arr = np.asarray(labels)
    if arr.shape != (n_faces,) or not np.issubdtype(arr.dtype, np.integer):
        raise InputError(f"{name}: expected ({n_faces},) integer part labels, got shape {arr.shape} dtype {arr.dtype}")
    arr = arr.astype(np.int64)
    if n_faces and arr.min() < 0:
        raise InputError(f"{name}: expected parts numbered from 0, got {arr.min()}")
    used = np.bincount(arr, minlength=1) > 0
    if not used.all():
        raise InputError(f"{name}: parts {np.flatnonzero(~used)[:5].tolist()} have no face (expected 0..K-1, each used)")
    return arr


def compact_labels(labels: np.ndarray) -> np.ndarray:
    """Renumber labels to ``0..K-1`` in order of first appearance (a new array)."""
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    order = np.argsort(np.argsort(first))
    return order[inverse.reshape(-1)].astype(np.int64)


def as_mesh_animation(frames, faces):
    """Validate an animation: ``(T, n, 3)`` frames and ``(m, 3)`` faces indexing them."""
    X = as_frames(frames)
    F = as_faces(faces, X.shape[1])
    return X, F


def as_markers(markers, n_source: int, n_target: int, name: str = "markers") -> np.ndarray:
    """Return marker pairs as ``(N, 2)`` int64 (source vertex, target vertex), checked.

    Every index must exist on its mesh, and no vertex may be used by two pairs: one source
    vertex sent to two places, or two source vertices sent to one target vertex, asks the
    correspondence fit for a tear or a fold.
    """
    mk = np.asarray(markers)
    if mk.ndim != 2 or mk.shape[1] != 2 or len(mk) == 0 or not np.issubdtype(mk.dtype, np.integer):
        raise InputError(f"{name}: expected a non-empty (N, 2) integer array of vertex pairs, got shape {mk.shape}, dtype {mk.dtype}")
    mk = np.ascontiguousarray(mk, dtype=np.int64)
    for col, n, what in ((0, n_source, "source"), (1, n_target, "target")):
        bad = np.flatnonzero((mk[:, col] < 0) | (mk[:, col] >= n))
        if bad.size:
            raise InputError(f"{name}: pair {bad[0] + 1} has {what} vertex {mk[bad[0], col]}, out of range: the {what} "
                             f"mesh has {n} vertices (indices are 0-based)")
        _, first, counts = np.unique(mk[:, col], return_index=True, return_counts=True)
        if (counts > 1).any():
            v = np.flatnonzero(counts > 1)[0]
            again = np.flatnonzero(mk[:, col] == mk[first[v], col])
            raise InputError(f"{name}: pairs {again[0] + 1} and {again[1] + 1} both use {what} vertex "
                             f"{mk[first[v], col]}; each vertex may be a marker once")
    return mk
