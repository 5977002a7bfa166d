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

from ..errors import InputError, regular_file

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
    #: report.json's ``rigidity_error`` (on the original mesh), the error-against-K chart's end.
    final_error: float | None = None
    #: ``(m,)`` figure of every face for a transfer (0 source, 1 target side by side), else None.
    figures: np.ndarray | None = None
    #: ``(up, view_dir)`` the figures were placed for (a transfer), else None (the sheet chooses).
    axes: tuple | None = None


def _read_labels(path, n_faces: int) -> np.ndarray:
    path = regular_file(path, "labels")
    try:
        labels = np.load(path) if path.suffix == ".npy" else np.loadtxt(path, dtype=np.int64, ndmin=1)
    except (OSError, ValueError) as exc:
        raise InputError(path, f"cannot read labels ({exc})") from None
    if labels.shape != (n_faces,):
        raise InputError(path, f"expected one label per face ({n_faces}), got shape {labels.shape}")
    return np.asarray(labels, dtype=np.int64)


def load_for_display(outdir, inputs=None, reference=None, labels_path=None, view="auto") -> Shown:
    """Frames, faces, labels and overlays for a result folder or an animation with labels.

    Parameters
    ----------
    outdir : path or None
        A folder written by ``nearrigid segment``; None with ``labels_path``.
    inputs : path or list of paths, optional
        The animation; default: the absolute paths ``report.json`` records (``input.paths``).
    reference : path, optional
        Reference-pose file for ``inputs``.
    labels_path : path, optional
        Labels for ``inputs`` when there is no result folder.
    view : str or (3,) float64
        For a transfer result: the view the two figures are placed side by side for
        (:func:`pipeline.qa.camera.view_axes`).
    """
    from nearrigid import rigidity_error

    from ..io.readers import read_animation

    if outdir is None:
        anim = read_animation(inputs[0] if len(inputs) == 1 else list(inputs), reference=reference)
        labels = _read_labels(labels_path, anim.n_faces)
        rig = rigidity_error(anim.frames, anim.faces, labels).per_part if anim.n_frames > 1 else None
        return Shown(anim.frames, anim.faces, labels, None, rig, None, None)

    from ..export_job import load_segment_input

    if _is_transfer(outdir):
        return load_transfer(outdir, inputs, reference, view)
    # Read again from the absolute paths recorded (or --input) and checked against the recorded
    # content hash, as export does: a moved or edited input is refused naming what differs.
    res, anim = load_segment_input(outdir, inputs, reference)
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
                 history, res.report.get("rigidity_error"))


def _is_transfer(outdir) -> bool:
    """A ``nearrigid transfer`` result: its report names a source and a target (see transfer_job)."""
    import json

    try:
        report = json.loads((Path(outdir) / "report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(report, dict) and "source" in report and "target" in report and "files" in report


def _target_frames(outdir: Path, report: dict):
    """The transferred animation: the frames entry of the report's files found in ``outdir``."""
    from ..io.readers import read_animation

    named = (report.get("files") or {}).get("frames")
    candidates = ([outdir / Path(named).name] if named else []) + [outdir / "frames", outdir / "transferred.npz"]
    for path in candidates:
        if path.exists():
            return read_animation(path)
    raise InputError(outdir, "a transfer result without its frames (no frames/ or transferred.npz)")


def load_transfer(outdir, inputs=None, reference=None, view="auto") -> Shown:
    """Source and target of a transfer result side by side, as one :class:`Shown` (figures 0 and 1).

    The source is re-read from the report's ``source`` (or ``inputs``); the parts are
    ``source_labels.npy`` and ``labels.npy`` (one part for each figure after a plain transfer).
    """
    import json

    from nearrigid import rigidity_error

    from ..io.readers import read_animation

    outdir = Path(outdir)
    from ..io.recorded_input import check_same_input, recorded_inputs

    report = json.loads((outdir / "report.json").read_text(encoding="utf-8"))
    record = report.get("source_input") or {"source": report["source"]}  # absolute paths and hashes, or as typed
    given = recorded_inputs(record) if inputs is None else list(inputs)
    try:
        source = read_animation(given[0] if len(given) == 1 else given, reference=reference)
    except InputError as exc:
        raise InputError(exc.path, f"{exc.problem} (the source of {outdir}; pass --input if it moved)") from None
    check_same_input(source, record, outdir, "the source")
    target = _target_frames(outdir, report)
    if target.n_frames != source.n_frames:
        raise InputError(outdir, f"has {target.n_frames} transferred frames but its source {source.n_frames}")
    Ls = _read_labels(outdir / "source_labels.npy", source.n_faces) if (outdir / "source_labels.npy").exists() \
        else np.zeros(source.n_faces, dtype=np.int64)
    Lt = _read_labels(outdir / "labels.npy", target.n_faces) if (outdir / "labels.npy").exists() \
        else np.zeros(target.n_faces, dtype=np.int64)
    frames, axes = side_by_side(source.frames, target.frames, view)
    faces = np.concatenate([source.faces, target.faces + source.n_vertices])
    figures = np.repeat([0, 1], [source.n_faces, target.n_faces])
    K = int(max(Ls.max(), Lt.max())) + 1
    rig = None
    if source.n_frames > 1 and Ls.max() + 1 == K:
        rig = rigidity_error(source.frames, source.faces, Ls).per_part
    return Shown(frames, faces, np.concatenate([Ls, Lt]), None, rig, None, None, figures=figures, axes=axes)


def side_by_side(A, B, view="auto", gap: float = 0.15):
    """``(T, nA + nB, 3)``: ``B`` moved beside ``A`` in every frame, along the camera's right.

    Also returns the camera's ``(up, view_dir)``: the one :func:`pipeline.qa.camera.view_axes`
    chooses for ``A`` and ``view``;
    in each frame ``B`` is shifted along its right axis so its left edge sits ``gap`` times
    ``A``'s size right of ``A``'s right edge, and to ``A``'s height.
    """
    from .camera import view_axes

    up, view_dir = view_axes(A, view)
    right = np.cross(up, view_dir)
    if np.linalg.norm(right) < 1e-9:  # from above
        right = np.cross(up, np.eye(3)[int(np.argmin(np.abs(up)))])
    right /= np.linalg.norm(right)
    size = float(np.ptp(A[0], axis=0).max()) or 1.0
    a, b = A @ right, B @ right
    shift = a.max(axis=1) - b.min(axis=1) + gap * size
    lift = (A @ up).min(axis=1) - (B @ up).min(axis=1)
    return np.concatenate([A, B + shift[:, None, None] * right + lift[:, None, None] * up], axis=1), (up, view_dir)


def _camera_arguments(shown: Shown, view) -> dict:
    from .camera import parse_view

    if shown.axes is not None:
        return {"up": shown.axes[0], "view_dir": shown.axes[1]}
    return {"up": None, "view_dir": parse_view(view) if isinstance(view, str) else view}


def sheet_arguments(shown: Shown, view="auto") -> dict:
    """Keyword arguments of :func:`pipeline.qa.render.render_sheet` for ``shown`` and ``--view``."""
    return {"face_heat": shown.face_heat, "rigidity_per_part": shown.rigidity_per_part, "part_history": shown.part_history,
            "final_error": shown.final_error, "figures": shown.figures, **_camera_arguments(shown, view)}


def viewer_arguments(shown: Shown, view="auto") -> dict:
    """Keyword arguments of :class:`pipeline.qa.viewer.AnimationViewer` for ``shown`` and ``--view``."""
    return {"face_heat": shown.face_heat, "feature_faces": shown.feature_faces, "coarse": shown.coarse,
            **_camera_arguments(shown, view)}
