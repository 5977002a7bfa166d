"""The rig record every exporter writes: a joint tree, its bind pose, keys per frame, a skin.

One record, whatever the file format (glTF, USD, FBX): the writers in ``pipeline/io`` only
serialise it, so every format shows the same joints, names and motion.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..rotations import matrix_quaternions, quaternion_matrices


@dataclass(frozen=True)
class Clip:
    """One animation of a rig: frames ``start .. stop - 1`` of the rig's keys."""

    name: str
    start: int
    stop: int


@dataclass(frozen=True, eq=False)
class Rig:
    """A skinned joint tree and its animation.

    Attributes
    ----------
    names : tuple of str, (K,)
        Unique joint names.
    parents : (K,) int64
        Parent joint, ``-1`` for the root.
    bind : (K, 4, 4) float64
        World matrix of every joint in the bind pose (the reference frame): its rotation is the
        joint's local axes, its translation the joint's position.
    rotations : (K, T, 4) float64
        Local rotation keys ``(x, y, z, w)``: each joint's frame relative to its parent's.
    translations : (K, T, 3) float64
        Local translation keys in the parent's frame (the root's: in the world).
    skin_joints : (n, J) int64
        Influencing joints per vertex.
    skin_weights : (n, J) float64
        Rows summing to 1.
    clips : tuple of Clip
        Named frame ranges of the keys; one clip ``"animation"`` over all frames by default.
    normals : (n, 3) float64 or None
        Unit vertex normals of the bind pose; None: the writer computes them from the faces.
    colors : (n, 3) float64 or None
        Vertex colours in ``[0, 1]`` (the part palette), or None.
    """

    names: tuple
    parents: np.ndarray
    bind: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    skin_joints: np.ndarray
    skin_weights: np.ndarray
    clips: tuple = field(default=())
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None

    @property
    def n_joints(self) -> int:
        return len(self.parents)

    @property
    def n_frames(self) -> int:
        return int(self.rotations.shape[1])

    def local_bind(self) -> np.ndarray:
        """``(K, 4, 4)``: every joint's bind matrix relative to its parent's."""
        local = self.bind.copy()
        child = np.flatnonzero(self.parents >= 0)
        local[child] = np.linalg.inv(self.bind[self.parents[child]]) @ self.bind[child]
        return local

    def all_clips(self) -> tuple:
        return self.clips or (Clip("animation", 0, self.n_frames),)


def local_matrices(rotations, translations) -> np.ndarray:
    """``(..., 4, 4)`` rigid matrices from quaternions ``(..., 4)`` and translations ``(..., 3)``."""
    R = quaternion_matrices(np.asarray(rotations, dtype=np.float64))
    out = np.zeros(R.shape[:-2] + (4, 4))
    out[..., :3, :3] = R
    out[..., :3, 3] = translations
    out[..., 3, 3] = 1.0
    return out


def world_matrices(parents, local) -> np.ndarray:
    """Compose ``(K, ..., 4, 4)`` local matrices down the joint tree into world matrices."""
    parents = np.asarray(parents, dtype=np.int64)
    G = np.empty_like(local)
    done = np.zeros(len(parents), dtype=bool)
    while not done.all():  # one pass per tree level (joints: tens)
        ready = np.flatnonzero(~done & ((parents < 0) | done[np.maximum(parents, 0)]))
        if ready.size == 0:
            raise ValueError("joint hierarchy has a cycle")
        for k in ready:
            p = parents[k]
            G[k] = local[k] if p < 0 else G[p] @ local[k]
        done[ready] = True
    return G


def skinning_motions(rig: Rig):
    """World skinning transforms ``x_t = R p + t`` of every joint and frame (``G_t @ bind^-1``).

    Returns
    -------
    R : (K, T, 3, 3) float64
    t : (K, T, 3) float64
    """
    G = world_matrices(rig.parents, local_matrices(rig.rotations, rig.translations))
    S = G @ np.linalg.inv(rig.bind)[:, None]
    return S[..., :3, :3], S[..., :3, 3]


def keys_from_motions(parents, bind, R, t):
    """Local keys that move every joint's skin by the world motion ``(R, t)`` from the bind pose.

    Parameters
    ----------
    parents : (K,) int64
    bind : (K, 4, 4) float64
    R : (K, T, 3, 3) float64
    t : (K, T, 3) float64

    Returns
    -------
    rotations : (K, T, 4) float64
        Sign-continuous quaternions ``(x, y, z, w)``.
    translations : (K, T, 3) float64

    Notes
    -----
    The joint's world matrix at frame ``t`` is ``G = M bind`` with ``M = [R | t]``; locally
    ``L = G_parent^-1 G``. Exact for any ``R`` that is a rotation.
    """
    from ..rotations import continuous_quaternions

    K, T = np.asarray(R).shape[:2]
    M = np.zeros((K, T, 4, 4))
    M[..., :3, :3] = R
    M[..., :3, 3] = t
    M[..., 3, 3] = 1.0
    G = M @ np.asarray(bind)[:, None]
    L = G.copy()
    parents = np.asarray(parents, dtype=np.int64)
    child = np.flatnonzero(parents >= 0)
    L[child] = np.linalg.inv(G[parents[child]]) @ G[child]
    quats = continuous_quaternions(matrix_quaternions(L[..., :3, :3]), axis=1)
    return quats, L[..., :3, 3].copy()


def part_rig(skeleton, skin, names=None, clips=(), axes=None, colors=None) -> Rig:
    """The rig of a part skeleton and a skin fitted to it.

    Parameters
    ----------
    skeleton : nearrigid.rig.skeleton.Skeleton
    skin : nearrigid.rig.skinning.Skin
        Its ``R, t`` are the joints' world motions from the reference pose; with ``skin.tree``
        (rotation-only joints) the joints sit at its pivots and every non-root joint's local
        translation keys are constant.
    names : sequence of str, optional
        Joint names; default ``part_00``, ``part_01``, ...
    clips : sequence of Clip
    axes : (K, 3, 3) float64, optional
        Bind rotations (:func:`nearrigid.rig.bone_frames.bone_frames`); default unrotated.
    colors : (n, 3) float64, optional
        Vertex colours.

    Returns
    -------
    Rig
        Bind pose: the reference frame, joints at ``skin.tree.pivots`` (else ``skeleton.joints``).
    """
    K = len(skeleton.parents)
    width = max(2, len(str(K - 1)))
    names = tuple(f"part_{k:0{width}d}" for k in range(K)) if names is None else tuple(str(s) for s in names)
    tree = getattr(skin, "tree", None)
    bind = np.tile(np.eye(4), (K, 1, 1))
    bind[:, :3, 3] = skeleton.joints if tree is None else tree.pivots
    if axes is not None:
        bind[:, :3, :3] = axes
    rotations, translations = keys_from_motions(skeleton.parents, bind, skin.R, skin.t)
    return Rig(names=names, parents=np.asarray(skeleton.parents, dtype=np.int64), bind=bind, rotations=rotations,
               translations=translations, skin_joints=np.asarray(skin.joints, dtype=np.int64),
               skin_weights=np.asarray(skin.weights, dtype=np.float64), clips=tuple(clips),
               colors=None if colors is None else np.asarray(colors, dtype=np.float64))
