"""``bone_frames()``: joint axes a rigger expects, local +Y along the bone to the child."""

from __future__ import annotations

import numpy as np


def _long_axis(points: np.ndarray) -> np.ndarray:
    """Unit principal axis of ``points (n, 3)`` (largest spread), sign undetermined."""
    if len(points) < 2:
        return np.array([0.0, 1.0, 0.0])
    Q = points - points.mean(axis=0)
    _, vecs = np.linalg.eigh(Q.T @ Q)
    return vecs[:, -1]


def _frame_from_y(y: np.ndarray) -> np.ndarray:
    """``(3, 3)`` rotation whose second column is ``y``; its first lies in the plane of ``y`` and
    the world axis least aligned with it, so the same direction always gets the same frame."""
    e = np.zeros(3)
    e[int(np.argmin(np.abs(y)))] = 1.0
    x = e - (e @ y) * y
    x /= np.linalg.norm(x)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def bone_frames(parents, joints, V, vertex_part) -> np.ndarray:
    """Bind rotations of every joint: local +Y from the joint toward its child.

    Parameters
    ----------
    parents : (K,) int64
        ``-1`` for the root.
    joints : (K, 3) float64
        Joint positions in the bind (reference) pose.
    V : (n, 3) float64
        The reference pose.
    vertex_part : (n,) int64
        Part (joint) of every vertex, ``-1`` for none.

    Returns
    -------
    (K, 3, 3) float64
        Rotations (columns: the joint's local x, y, z in world coordinates).

    Notes
    -----
    A joint with children points at the mean of its children's joints; a leaf (or a joint whose
    children sit on it) along its part's principal axis, signed from the joint toward the part's
    centroid (away from the parent: the joint is on the boundary with it). Local x is the world axis least aligned with
    +Y, made orthogonal to it; z completes a right-handed frame.
    """
    parents = np.asarray(parents, dtype=np.int64)
    joints = np.asarray(joints, dtype=np.float64)
    V = np.asarray(V, dtype=np.float64)
    vp = np.asarray(vertex_part, dtype=np.int64)
    K = len(parents)
    scale = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0))) or 1.0
    out = np.empty((K, 3, 3))
    for k in range(K):  # joints (tens)
        kids = np.flatnonzero(parents == k)
        d = joints[kids].mean(axis=0) - joints[k] if kids.size else np.zeros(3)
        if np.linalg.norm(d) <= 1e-6 * scale:
            mine = V[vp == k]
            axis = _long_axis(mine)
            away = (mine.mean(axis=0) if len(mine) else joints[k]) - joints[k]
            if parents[k] >= 0 and np.linalg.norm(away) <= 1e-6 * scale:
                away = joints[k] - joints[parents[k]]
            d = axis if axis @ away >= 0 else -axis
        out[k] = _frame_from_y(d / np.linalg.norm(d))
    return out
