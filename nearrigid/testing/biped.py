"""A walking biped with known parts and a known facing (the QA camera's test figure).

Built with :mod:`nearrigid.testing.synthetic`'s bones and skinning: pelvis and torso, head, two
arms, two legs of thigh, shin and a foot whose toes point forward (+x in model units, y left,
z up). The legs and arms swing in opposite phase about the y axis; the root walks forward.
"""

from __future__ import annotations

import numpy as np

from .synthetic import SyntheticAnimation, _Bone, _build, _check_common, resolution_for_faces  # noqa: F401

Y = (0.0, 1.0, 0.0)


def _biped_skeleton() -> list:
    bones = [_Bone("torso", -1, (((-0.12, -0.22, 0.9), (0.12, 0.22, 1.5)),), (0.0, 0.0, 0.9), (0.0, 0.0, 1.0)),
             _Bone("head", 0, (((-0.1, -0.1, 1.5), (0.12, 0.1, 1.78)),), (0.0, 0.0, 1.5), Y)]
    for side, y in (("l", 0.11), ("r", -0.11)):
        thigh = len(bones)
        bones.append(_Bone(f"thigh_{side}", 0, (((-0.07, y - 0.07, 0.5), (0.07, y + 0.07, 0.9)),), (0.0, y, 0.9), Y))
        bones.append(_Bone(f"shin_{side}", thigh, (((-0.06, y - 0.06, 0.1), (0.06, y + 0.06, 0.5)),), (0.0, y, 0.5), Y))
        bones.append(_Bone(f"foot_{side}", thigh + 1, (((-0.08, y - 0.06, 0.0), (0.26, y + 0.06, 0.1)),), (0.0, y, 0.1), Y))
    for side, y in (("l", 0.28), ("r", -0.28)):
        bones.append(_Bone(f"arm_{side}", 0, (((-0.05, y - 0.05, 0.95), (0.05, y + 0.05, 1.45)),), (0.0, y, 1.45), Y))
    return bones


#: Swing of each joint (radians at full stride) and its phase: legs and arms opposite.
_SWING = {"head": (0.1, 0.0), "thigh_l": (0.5, 0.0), "shin_l": (0.4, 0.6), "foot_l": (0.15, 1.2),
          "thigh_r": (0.5, np.pi), "shin_r": (0.4, np.pi + 0.6), "foot_r": (0.15, np.pi + 1.2),
          "arm_l": (0.4, np.pi), "arm_r": (0.4, 0.0)}


def walking_biped(n_frames: int = 12, target_faces: int = 3000, travel: float = 1.0,
                  heading_deg: float = 0.0) -> SyntheticAnimation:
    """A biped about 1.8 units tall walking ``travel`` units along its heading (z up).

    Parameters
    ----------
    n_frames : int
        ``T >= 2``; frame 0 is the rest pose (standing, feet together).
    target_faces : int
        About this many faces.
    travel : float
        Distance walked forward over the clip (0: walking in place).
    heading_deg : float
        The direction it faces and walks, in degrees about +z from +x.

    Returns
    -------
    SyntheticAnimation
        Model units turned by ``heading_deg``: the figure faces ``(cos h, sin h, 0)``.
    """
    bones = _biped_skeleton()
    r = resolution_for_faces_biped(bones, target_faces)
    s = np.arange(n_frames) / (n_frames - 1)
    angles = np.zeros((n_frames, len(bones)))
    for b, bone in enumerate(bones):  # bones (11)
        amp, phase = _SWING.get(bone.name, (0.0, 0.0))
        angles[:, b] = amp * (np.sin(2 * np.pi * 1.5 * s + phase) - np.sin(phase))
    root_R = np.broadcast_to(np.eye(3), (n_frames, 3, 3)).copy()
    root_t = np.stack([travel * s, np.zeros(n_frames), 0.02 * np.sin(6 * np.pi * s)], axis=1)
    anim = _build(bones, n_frames, r, 0.0, 4, angles, root_R, root_t, "biped")
    h = np.radians(heading_deg)
    Rz = np.array([[np.cos(h), -np.sin(h), 0.0], [np.sin(h), np.cos(h), 0.0], [0.0, 0.0, 1.0]])
    return SyntheticAnimation(np.ascontiguousarray(anim.frames @ Rz.T), anim.faces, anim.face_parts, anim.vertex_parts,
                              anim.part_names, anim.part_parents, anim.part_joints @ Rz.T, anim.part_axes @ Rz.T)


def resolution_for_faces_biped(bones, target_faces: int) -> float:
    """Voxel cells per unit giving about ``target_faces`` faces (faces grow with its square)."""
    from .synthetic import _face_count

    r0 = 20.0
    return r0 * np.sqrt(target_faces / max(_face_count(bones, r0), 1))
