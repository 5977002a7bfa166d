"""Gather what the renderer and the viewer show from a result folder (or an animation + labels).

A result folder holds labels, the heat map, feature faces and the coarse mesh, but not the
animation itself (it can be gigabytes); the animation is re-read from the input recorded in
``report.json``, or from ``--input`` when it moved.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Shown:
    """Arrays for :func:`pipeline.qa.render.render_sheet` and :func:`pipeline.qa.viewer.view`."""

    frames: np.ndarray
    faces: np.ndarray
    labels: np.ndarray
    face_heat: np.ndarray | None
    rigidity_per_part: np.ndarray | None
    feature_faces: np.ndarray | None
    coarse: tuple | None
    part_history: list | None = None


def _read_labels(path, n_faces: int) -> np.ndarray:
    path = Path(path)
    try:
        labels = np.load(path) if path.suffix == ".npy" else np.loadtxt(path, dtype=np.int64, ndmin=1)
    except (OSError, ValueError) as exc:
        raise InputError(path, f"cannot read labels ({exc})") from None
    if labels.shape != (n_faces,):
        raise InputError(path, f"expected one label per face ({n_faces}), got shape {labels.shape}")
    return np.asarray(labels, dtype=np.int64)


def load_for_display(outdir, inputs=None, reference=None, labels_path=None) -> Shown:
    """Frames, faces, labels and overlays for a result folder or an animation with labels.

    Parameters
    ----------
    outdir : path or None
        A folder written by ``nearrigid segment``; None with ``labels_path``.
    inputs : path or list of paths, optional
        The animation; default: ``report.json``'s ``input.source``.
    reference : path, optional
        Reference-pose file for ``inputs``.
    labels_path : path, optional
        Labels for ``inputs`` when there is no result folder.
    """
    from nearrigid import rigidity_error

    from ..io.readers import read_animation

    if outdir is None:
        anim = read_animation(inputs[0] if len(inputs) == 1 else list(inputs), reference=reference)
        labels = _read_labels(labels_path, anim.n_faces)
        rig = rigidity_error(anim.frames, anim.faces, labels).per_part if anim.n_frames > 1 else None
        return Shown(anim.frames, anim.faces, labels, None, rig, None, None)

    from ..io.outputs import load_results

    res = load_results(outdir)
    if res.report.get("clips"):  # several clips (or one recorded as a clip): read and checked one by one
        from ..io.clips import reread_clips

        anim = reread_clips(res.report["clips"], outdir, inputs, reference)
        inputs = [anim.source]
    else:
        if inputs is None:
            source = res.report.get("input", {}).get("source")
            if not source:
                raise InputError(outdir, "report.json names no input; pass the animation with --input")
            inputs = [source]
        try:
            anim = read_animation(inputs[0] if len(inputs) == 1 else list(inputs), reference=reference)
        except InputError as exc:
            raise InputError(exc.path, f"{exc.problem} (the animation of {outdir}; pass --input if it moved)") from None
    if anim.n_faces != len(res.labels) or anim.n_vertices != len(res.reference):
        raise InputError(
            inputs[0], f"has {anim.n_vertices} vertices / {anim.n_faces} faces but {outdir} was made from "
            f"{len(res.reference)} / {len(res.labels)}: not the same animation")
    names = res.report.get("input", {}).get("frame_names")
    if names and list(anim.frame_names) != list(names):
        log.warning("%s: frames differ from the ones %s was made from", anim.source, outdir)
    rig = np.array([p.get("rigidity_error", np.nan) for p in res.report.get("parts", [])], dtype=np.float64)
    heat = res.face_deformation if res.D_computed else None
    features = np.concatenate(res.feature_faces) if len(res.feature_faces) else None
    coarse = None
    if res.coarse is not None:
        c = res.coarse
        coarse = (c.frames, c.faces, c.labels, c.face_deformation, np.concatenate(c.feature_faces) if len(c.feature_faces) else None)
    history = [(h["parts"], h["rigidity_error"]) for h in (res.report.get("part_count") or {}).get("history", [])] or None
    return Shown(anim.frames, anim.faces, res.labels, heat, rig if rig.size == res.labels.max() + 1 else None, features, coarse,
                 history)
