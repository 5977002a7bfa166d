"""A biped for :func:`nearrigid.testing.synthetic.articulated_animation` (``shape="biped"``).

Three torso patches stacked into a spine (pelvis, abdomen, chest), neck and head, arms held
out sideways (T-pose) and legs of three segments, mirrored across the ``y = 0`` plane (model
units: x forward, y left, z up; about 1.85 tall). A rig of it should chain the torso patches
into a spine rather than hang everything from one of them.
"""

from __future__ import annotations

X, Y, Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)


def biped_bones(bone) -> list:
    """The bones, parents before children; ``bone(name, parent, boxes, joint, axis)`` makes one."""
    bones = [
        bone("pelvis", -1, (((-0.12, -0.2, 0.9), (0.12, 0.2, 1.1)),), (0.0, 0.0, 1.0), Z),
        bone("abdomen", 0, (((-0.11, -0.19, 1.1), (0.11, 0.19, 1.3)),), (0.0, 0.0, 1.1), Y),
        bone("chest", 1, (((-0.12, -0.21, 1.3), (0.12, 0.21, 1.55)),), (0.0, 0.0, 1.3), X),
        bone("neck", 2, (((-0.05, -0.05, 1.55), (0.05, 0.05, 1.65)),), (0.0, 0.0, 1.55), Y),
        bone("head", 3, (((-0.1, -0.09, 1.65), (0.12, 0.09, 1.87)),), (0.0, 0.0, 1.65), Z),
    ]
    for side, s in (("l", 1.0), ("r", -1.0)):
        def box(lo, hi):
            y0, y1 = sorted((s * lo[1], s * hi[1]))
            return ((lo[0], y0, lo[2]), (hi[0], y1, hi[2]))

        arm = len(bones)
        bones.append(bone(f"upper_arm_{side}", 2, (box((-0.05, 0.21, 1.42), (0.05, 0.5, 1.53)),), (0.0, s * 0.21, 1.475), Z))
        bones.append(bone(f"forearm_{side}", arm, (box((-0.05, 0.5, 1.42), (0.05, 0.8, 1.53)),), (0.0, s * 0.5, 1.475), Z))
        thigh = len(bones)
        bones.append(bone(f"thigh_{side}", 0, (box((-0.07, 0.03, 0.5), (0.07, 0.17, 0.9)),), (0.0, s * 0.1, 0.9), Y))
        bones.append(bone(f"shin_{side}", thigh, (box((-0.06, 0.04, 0.1), (0.06, 0.16, 0.5)),), (0.0, s * 0.1, 0.5), Y))
        bones.append(bone(f"foot_{side}", thigh + 1, (box((-0.07, 0.03, 0.0), (0.22, 0.17, 0.1)),), (0.0, s * 0.1, 0.1), Y))
    return bones
