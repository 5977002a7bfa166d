"""The one place where the pipeline moves between the input's units and unit coordinates.

``segment_animation`` and the transfer job work on the animation mapped by
:func:`nearrigid.unit_frame.unit_frame` of its reference pose (so coordinates of 1e-200 or 1e200
neither underflow nor overflow in areas and quadrics), and hand back everything measured in
length units in the input's own units: rigid translations, coarse positions, ``D_ij`` (inverse
length), transferred frames.
"""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np

import nearrigid
from nearrigid.unit_frame import UnitFrame, unit_frame

from .animation import Animation
from .errors import InputError


def to_unit(X, frame: UnitFrame, source="") -> np.ndarray:
    """``frame.to_unit(X)``, its one refusal (a span beyond float64) naming ``source``."""
    try:
        return frame.to_unit(X)
    except nearrigid.InputError as exc:
        raise InputError(source, str(exc)) from None


def unit_animation(anim: Animation) -> tuple[Animation, UnitFrame]:
    """``anim`` in the unit frame of its reference pose, and that frame (``anim`` itself if identity)."""
    frame = unit_frame(anim.frames[0])
    if frame.is_identity:
        return anim, frame
    unit = copy.copy(anim)  # not Animation(...): the frames were validated once, on reading
    unit.frames = to_unit(anim.frames, frame, anim.source)
    return unit, frame


def result_in_input_units(result, frame: UnitFrame):
    """A :class:`pipeline.run.PipelineResult` computed in ``frame``, in the input's units.

    Labels, features, rotations and the rigidity error (a ratio to the bounding-box diagonal) are
    the same in both frames; translations, coarse positions and every ``D_ij`` (Eq. 4, inverse
    length) are converted.
    """
    if frame.is_identity:
        return result
    s = frame.scale
    seg = result.segmentation
    seg = replace(seg, D=seg.D / s, D_scale=float(seg.D_scale / s), face_deformation=seg.face_deformation / s)
    coarse = result.coarse
    if coarse is not None:
        coarse = replace(coarse, frames=frame.from_unit(coarse.frames))
    return replace(result, D=result.D / s, face_deformation=result.face_deformation / s, coarse=coarse,
                   segmentation=seg, t=frame.translations_from_unit(result.R, result.t))
