"""The input a result was made from, as ``report.json`` records it, and the check that a re-read
animation is that input (``render``, ``view``, ``export``).

``input`` in ``report.json`` holds, besides the summary (:mod:`pipeline.report`):

``paths``
    The absolute paths read (the clips' inputs, else the source when it names a path), so a
    command run from another folder reads the same files and never a namesake.
``content_sha256``
    :meth:`pipeline.animation.Animation.digest`: the frames and faces as read.
``faces_sha256``, ``reference_sha256``
    The same hash of the faces alone and of the reference pose alone (:func:`part_digests`), so
    a refusal says what differs: the connectivity, the reference pose or the later frames.

A clip's entry (``clips``) carries ``faces_sha256`` / ``reference_sha256`` of its own.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from ..errors import InputError


def _sha(tag: bytes, array, dtype: str) -> str:
    a = np.ascontiguousarray(array, dtype=dtype)
    h = hashlib.sha256(tag)
    h.update(np.array(a.shape, dtype="<i8").tobytes())
    h.update(memoryview(a).cast("B"))
    return h.hexdigest()


def part_digests(frames, faces) -> dict:
    """``faces_sha256`` and ``reference_sha256`` of ``frames (T, n, 3)`` / ``faces (m, 3)``."""
    return {"faces_sha256": _sha(b"nearrigid-faces\0", faces, "<i8"),
            "reference_sha256": _sha(b"nearrigid-reference\0", frames[0], "<f8")}


def input_record(anim) -> dict:
    """What ``report.json``'s ``input`` records about where and what the input is (see the module notes)."""
    if anim.clips:
        paths = [p for c in anim.clips for p in c.inputs]
    else:
        paths = [os.path.abspath(anim.source)] if anim.source and os.path.exists(anim.source) else []
    return {"paths": paths, **part_digests(anim.frames, anim.faces)}


def recorded_inputs(record: dict) -> list | None:
    """The inputs to read again: ``paths`` (absolute), else the ``source`` of older reports; None without either."""
    paths = record.get("paths")
    if paths:
        return [str(p) for p in paths]
    return [record["source"]] if record.get("source") else None


def what_differs(anim, record: dict, counts=None) -> str | None:
    """None when ``anim`` is the recorded input (its content hash), else what differs, in words.

    Parameters
    ----------
    anim : pipeline.animation.Animation
    record : dict
        ``report.json``'s ``input`` or one of its ``clips``.
    counts : tuple, optional
        ``(frames, vertices, faces)`` of the result when the record has no counts.
    """
    if record.get("content_sha256") is not None and anim.digest() == record["content_sha256"]:
        return None
    frames, vertices, faces = counts or (record.get("frames"), record.get("vertices"), record.get("faces"))
    now = (anim.n_frames, anim.n_vertices, anim.n_faces)
    if None not in (frames, vertices, faces) and now != (frames, vertices, faces):
        return (f"{now[0]} frames / {now[1]} vertices / {now[2]} faces where the result was made from "
                f"{frames} / {vertices} / {faces}")
    if record.get("content_sha256") is None:
        return None
    digests = part_digests(anim.frames, anim.faces)
    if record.get("faces_sha256") and digests["faces_sha256"] != record["faces_sha256"]:
        return "other faces (the same counts, another connectivity or face order)"
    if record.get("reference_sha256") and digests["reference_sha256"] != record["reference_sha256"]:
        return "another reference pose (frame 0 moved: edited, or another reference file)"
    if record.get("reference_sha256"):
        return "other frames after the reference pose (the faces and frame 0 are the same)"
    return "its content hash changed: edited, or another reference pose"


def check_same_input(anim, record: dict, outdir, what: str = "the animation", counts=None) -> None:
    """InputError naming ``anim.source`` and what differs when it is not the recorded input."""
    differs = what_differs(anim, record, counts)
    if differs is not None:
        raise InputError(anim.source, f"is not {what} {Path(outdir)} was made from: {differs}; pass --input "
                                      f"with the original")
