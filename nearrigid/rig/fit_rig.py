"""``fit_rig()``: parts and their rigid motions -> a rig a TD can pose.

Skeleton along the longest part boundaries (:mod:`nearrigid.rig.skeleton`), joints at the pivots
with rotation-only channels (:mod:`nearrigid.rig.rotation_joints`), a rigid or smooth skin on
them (:mod:`nearrigid.rig.skinning`), bones along the limbs (:mod:`nearrigid.rig.bone_frames`)
and mirrored names (:mod:`nearrigid.rig.joint_names`), as one :class:`nearrigid.rig.rig.Rig`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..constants import SKIN_ITERATIONS

SKINS = ("rigid", "smooth")


@dataclass(frozen=True, eq=False)
class RigFit:
    """A fitted rig and what it cost.

    Attributes
    ----------
    rig : nearrigid.rig.rig.Rig
    skeleton : nearrigid.rig.skeleton.Skeleton
    free_error : float
        The parts' piecewise-rigid error (free joints), ``1000 RMS / diagonal``.
    rigid_error : float
        The rigid skin's error with rotation-only joints.
    error : float
        The fitted skin's error (``rigid_error`` for a rigid skin), before writing.
    """

    rig: object
    skeleton: object
    free_error: float
    rigid_error: float
    error: float


def fit_rig(frames, faces, labels, vertex_part, R, t, *, skin: str = "rigid", iterations: int = SKIN_ITERATIONS,
            names=None, colors=None, progress=None) -> RigFit:
    """Fit a rig with rotation-only joints to a part animation.

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference (bind) pose.
    faces : (m, 3) int64
    labels : (m,) int64
        Part of every face.
    vertex_part : (n,) int64
        Part of every vertex (:func:`nearrigid.vertex_labels`); ``-1`` follows the root.
    R : (K, T, 3, 3) float64
        Free rigid motions of the parts.
    t : (K, T, 3) float64
    skin : {"rigid", "smooth"}
    iterations : int
        Smooth-skin alternations.
    names : sequence of str, optional
        Joint names; default :func:`nearrigid.rig.joint_names.joint_names`.
    colors : (n, 3) float64, optional
        Vertex colours the rig carries to the file.
    progress : callable, optional
        The smooth skin's ``progress(i, total)``.

    Returns
    -------
    RigFit
    """
    from .bone_frames import bone_frames
    from .joint_names import joint_names
    from .rig import part_rig
    from .rotation_joints import rotation_joints
    from .skeleton import part_skeleton
    from .skinning import rigid_skin, skinning_error, smooth_skin

    if skin not in SKINS:
        raise ValueError(f"skin: expected one of {SKINS}, got {skin!r}")
    X = np.asarray(frames, dtype=np.float64)
    vp = np.asarray(vertex_part, dtype=np.int64)
    used = vp >= 0
    skeleton = part_skeleton(X[0], faces, labels)
    free = rigid_skin(vp, R, t, fallback=skeleton.root)
    free_error = skinning_error(X, free.joints, free.weights, free.R, free.t, used=used)
    Rc, tc, tree = rotation_joints(X, vp, skeleton.parents, R, t, skeleton.joints)
    fit = rigid_skin(vp, Rc, tc, fallback=skeleton.root)
    fit = type(fit)(joints=fit.joints, weights=fit.weights, R=fit.R, t=fit.t, tree=tree)
    rigid_error = skinning_error(X, fit.joints, fit.weights, fit.R, fit.t, used=used)
    if skin == "smooth":
        fit = smooth_skin(X, vp, skeleton.adjacency, Rc, tc, iterations=int(iterations), progress=progress, tree=tree)
        joints = fit.joints.copy()
        joints[~used, 0] = skeleton.root
        fit = type(fit)(joints=joints, weights=fit.weights, R=fit.R, t=fit.t, tree=fit.tree)
    error = skinning_error(X, fit.joints, fit.weights, fit.R, fit.t, used=used)
    pivots = fit.tree.pivots
    if names is None:
        names = joint_names(X[0], vp, skeleton.parents, pivots)
    axes = bone_frames(skeleton.parents, pivots, X[0], vp)
    rig = part_rig(skeleton, fit, names=names, axes=axes, colors=colors)
    return RigFit(rig=rig, skeleton=skeleton, free_error=float(free_error), rigid_error=float(rigid_error),
                  error=float(error))
