"""The joint tree of rotation-only joints: hierarchy, rest pivots, composition of motions.

Non-root joint ``k`` turns by ``Q_k`` about its pivot ``c_k`` relative to its parent ``p``:
``R_k = R_p Q_k``, ``t_k = R_p c_k + t_p - R_k c_k``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class JointTree:
    """A joint hierarchy with rest pivots.

    Attributes
    ----------
    parents : (K,) int64
        ``-1`` for the root (exactly one).
    pivots : (K, 3) float64
        Rest position of every joint (the root's: where its rotation keys turn about).
    centres : (K, 3) float64
        Where each pivot is pulled to: the centre of the boundary with its parent.
    """

    parents: np.ndarray
    pivots: np.ndarray
    centres: np.ndarray

    @property
    def order(self) -> np.ndarray:
        """Joints with every parent before its children."""
        return tree_order(self.parents)

    def subtrees(self) -> np.ndarray:
        """``(K, K)`` bool: ``[j, i]`` when joint ``i`` is ``j`` or below it."""
        K = len(self.parents)
        sub = np.eye(K, dtype=bool)
        for k in tree_order(self.parents)[::-1]:  # joints (tens), children first
            if self.parents[k] >= 0:
                sub[self.parents[k]] |= sub[k]
        return sub


def tree_order(parents) -> np.ndarray:
    """``(K,)`` joints by depth (parents first), ties by index; ValueError on a cycle."""
    parents = np.asarray(parents, dtype=np.int64)
    depth = np.full(len(parents), -1)
    depth[parents < 0] = 0
    for _ in range(len(parents)):  # one pass per level (joints: tens)
        todo = (depth < 0) & (depth[np.maximum(parents, 0)] >= 0) & (parents >= 0)
        if not todo.any():
            break
        depth[todo] = depth[parents[todo]] + 1
    if (depth < 0).any():
        raise ValueError("joint hierarchy has a cycle")
    return np.lexsort((np.arange(len(parents)), depth)).astype(np.int64)


def compose_motions(tree: JointTree, R_root, t_root, Q) -> tuple[np.ndarray, np.ndarray]:
    """World motions ``(K, T, 3, 3), (K, T, 3)`` of local rotations ``Q (K, T, 3, 3)`` about the pivots."""
    R = np.empty_like(Q)
    t = np.empty(Q.shape[:2] + (3,))
    c = tree.pivots
    for k in tree.order:  # joints (tens), each vectorised over frames
        p = tree.parents[k]
        if p < 0:
            R[k], t[k] = R_root, t_root
            continue
        R[k] = R[p] @ Q[k]
        t[k] = R[p] @ c[k] + t[p] - R[k] @ c[k]
    return R, t
