"""``nearrigid export``: a segment result folder -> a rig (``NAME.glb``, ``.usd*`` or ``.fbx``) + ``NAME.glb.export.json``.

The result folder holds the parts (``labels.npy``) and their rigid motions (``rigid.npz``) but
not the animation, which is re-read from the input ``report.json`` records and checked against
the content hash recorded there. The rig is fitted (:func:`nearrigid.rig.fit_rig.fit_rig`:
rotation-only joints at the pivots, a rigid or smooth skin, bones along the limbs, mirrored
names, part colours), the file is written into a temporary folder beside it, read back and
played (:func:`pipeline.io.gltf.skin_motions`) to measure the error of what was written, then
landed with its report, which names its sha256 (:mod:`pipeline.io.provenance`: an existing file
is replaced only when nearrigid wrote it; a kill or a full disk never leaves a report that
describes another file than the one beside it).
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from .errors import InputError, regular_file

log = logging.getLogger(__name__)

SKINS = ("rigid", "smooth")
#: Colour of a vertex in no face (in no part).
UNASSIGNED_GREY = (0.5, 0.5, 0.5)
DEFAULT_FPS = 30.0
#: ``--fps`` accepted, frames per second (:func:`check_fps`).
FPS_RANGE = (1e-3, 1000.0)
#: The report written beside the exported file ``NAME.glb`` is ``NAME.glb`` + this suffix.
REPORT_SUFFIX = ".export.json"
#: Export formats by suffix; ``pipeline.export_formats.WRITERS[format]`` writes and measures each.
FORMATS = {".glb": "glb", ".usd": "usd", ".usda": "usd", ".usdc": "usd", ".fbx": "fbx"}


def report_path(dest) -> Path:
    """``NAME.glb.export.json`` beside ``NAME.glb``: one report per exported file, so two exports
    into one folder (``horse.glb`` and ``horse.usd`` too) keep their own."""
    dest = Path(dest)
    return dest.with_name(dest.name + REPORT_SUFFIX)


def find_report(dest) -> dict | None:
    """The complete report of the file now at ``dest`` (its sha256 checked), else None.

    Reads ``NAME.glb.export.json``, else the ``NAME.export.json`` of earlier versions when it
    names ``dest`` (those carry no hash: their ``file_bytes`` must match).
    """
    from .io.provenance import describes, read_report

    dest = Path(dest)
    report = read_report(report_path(dest))
    if report is not None:
        return report if describes(report, dest) else None
    legacy = read_report(dest.with_name(dest.stem + REPORT_SUFFIX))
    if legacy is None or Path(legacy.get("file", "")).name != dest.name or "file_sha256" in legacy:
        return None
    return legacy if dest.is_file() and dest.stat().st_size == legacy.get("file_bytes") else None


def check_destination(dest) -> Path:
    """Refuse a destination that cannot be written, before any work; return it as a Path."""
    dest = Path(dest)
    if dest.is_dir():
        raise InputError(dest, f"is a folder; give a file name ending in {', '.join(FORMATS)}")
    if dest.suffix.lower() not in FORMATS:
        raise InputError(dest, f"expected a file name ending in {', '.join(FORMATS)}")
    parent = dest.parent
    existing = parent
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise InputError(dest, f"cannot be created: {existing} is not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(dest, f"cannot be written: no permission to write in {existing}")
    if existing == parent:
        from .io.atomic import sibling

        # What the atomic writer will do; some folders refuse new files whatever the mode bits say.
        # The probe has the writer's temporary name, so one a kill leaves behind is removed by
        # the next write of ``dest`` (pipeline.io.atomic.recover).
        probe = sibling(dest, "tmp")
        try:
            fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except OSError as exc:
            raise InputError(dest, f"cannot be written in {parent} ({exc.strerror or exc})") from None
        os.close(fd)
        with contextlib.suppress(FileNotFoundError):  # another run's recover may have taken it
            os.unlink(probe)
    from .io.provenance import check_replaceable

    check_replaceable(dest, report_path(dest))  # never a file nearrigid did not write
    from .export_formats import check

    check(FORMATS[dest.suffix.lower()], dest)
    return dest


def check_fps(fps) -> float:
    """``fps`` as a float, or InputError naming ``--fps`` when it is not in :data:`FPS_RANGE`.

    ``export``, ``segment`` / ``batch --export``, ``transfer --cache`` and ``view`` take it: above
    1000 no player shows the frames (and ``1e308`` puts every key at time 0); below 0.001 (a
    frame every 1000 s) key times leave float32 seconds (``1e-300`` wrote Infinity).
    """
    lo, hi = FPS_RANGE
    fps = float(fps)
    if not lo <= fps <= hi:  # NaN fails too
        raise InputError("--fps", f"expected a frame rate in (0, {hi:g}] frames per second, at least {lo:g}; "
                                  f"got {fps:g}")
    return fps


def _read_input(outdir, inputs, reference, progress, mesh=None):
    from .io.cache_reader import CACHE_EXTENSIONS
    from .io.readers import read_animation

    bar = progress("reading the input animation") if progress is not None else None
    mesh = mesh if Path(inputs[0]).suffix.lower() in CACHE_EXTENSIONS else None
    try:
        return read_animation(inputs[0] if len(inputs) == 1 else inputs, reference=reference, progress=bar, mesh=mesh)
    except InputError as exc:
        raise InputError(exc.path, f"{exc.problem} (the input of {outdir}; pass --input if it moved)") from None


def load_segment_input(outdir, inputs=None, reference=None, progress=None):
    """The result folder and its animation, checked to be the one the result was made from.

    ``progress(stage)`` (optional) is told when the reading starts and gives its bar.

    Returns
    -------
    results : pipeline.io.outputs.Results
    anim : pipeline.animation.Animation
    """
    from .io.outputs import load_results
    from .io.recorded_input import check_same_input, recorded_inputs

    outdir = Path(outdir)
    if not (outdir / "report.json").is_file() and outdir.is_dir():
        raise InputError(outdir, "not a `nearrigid segment` result folder (no report.json)")
    res = load_results(outdir)
    if res.report.get("tool") != "nearrigid segment":
        raise InputError(outdir / "report.json", f"not written by `nearrigid segment` (tool: {res.report.get('tool')!r})")
    recorded = res.report.get("input") or {}
    clips = res.report.get("clips")
    mesh = (recorded.get("cache") or {}).get("mesh")  # a cache's mesh: the one the result was made from
    if clips:  # every clip read again and checked against its own content hash
        from .io.clips import reread_clips

        anim = reread_clips(clips, outdir, inputs, reference, stage=progress, mesh=mesh)
    else:
        if inputs is None:
            inputs = recorded_inputs(recorded)  # absolute paths: never a namesake in the current folder
            if not inputs:
                raise InputError(outdir / "report.json", "names no input animation; pass it with --input")
        anim = _read_input(outdir, [str(p) for p in inputs], reference, progress, mesh)
    counts = (res.R.shape[1], len(res.reference), len(res.labels))
    check_same_input(anim, {"content_sha256": None} if clips else recorded, outdir, counts=counts)
    if (clips or recorded.get("content_sha256") is None) and not np.array_equal(anim.faces, res.faces):
        raise InputError(anim.source, f"is not the animation {outdir} was made from: other faces")
    return res, anim


def export_animation(outdir, dest, skin: str = "rigid", fps: float = DEFAULT_FPS, inputs=None, reference=None,
                     iterations: int | None = None, progress=None, anim=None, results=None,
                     recorded_path=None, joint_names=None) -> dict:
    """Export a segment result folder as a skinned glTF and write ``NAME.export.json`` beside it.

    Parameters
    ----------
    outdir : path
        A ``nearrigid segment`` result folder.
    dest : path
        The ``.glb`` to write (atomically; its folder is created).
    skin : {"rigid", "smooth"}
    fps : float
        Frames per second of the keys.
    inputs, reference : optional
        The animation when it moved (default: the input recorded in ``report.json``).
    iterations : int, optional
        Smooth-skin alternations (default :data:`nearrigid.constants.SKIN_ITERATIONS`).
    progress : callable, optional
        ``progress(stage)`` returning a bar ``(i, n)`` or None (:class:`pipeline.progress.StageProgress`).
    anim, results : optional
        The animation and the loaded result folder when the caller has them (``segment --export``).
    recorded_path : path, optional
        Where ``dest`` will end up, for the report (``dest`` is then inside a temporary folder).
    joint_names : path, optional
        A JSON file renaming joints (:func:`read_joint_names`).

    Returns
    -------
    dict
        The content of ``NAME.export.json`` (:func:`report_path`).
    """
    if skin not in SKINS:
        raise InputError("--skin", f"expected one of {', '.join(SKINS)}, got {skin!r}")
    fps = check_fps(fps)
    dest = check_destination(dest)
    overrides = read_joint_names(joint_names) if joint_names is not None else None
    stage = progress if progress is not None else (lambda name: None)
    timings = {}
    t0 = time.perf_counter()
    if anim is None or results is None:
        results, anim = load_segment_input(outdir, inputs, reference, progress=progress)
    timings["read"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    fitted = _fit(anim, results, skin, iterations, stage, overrides, joint_names)
    timings["fit"] = time.perf_counter() - t1
    stage(f"writing {recorded_path or dest}")
    report = _write_unit(dest, outdir, recorded_path, anim, results, fitted, skin, fps, timings, t0)
    log.debug("export: %s", report)
    return report


def _write_unit(dest, outdir, recorded_path, anim, results, fitted, skin, fps, timings, t0) -> dict:
    """Write and play the file in a temporary folder beside ``dest``, then land it with its report
    (:func:`pipeline.io.provenance.land_with_report`: a kill or a full disk never leaves a
    report describing another file than the one at ``dest``)."""
    from .io.atomic import staging_dir
    from .io.provenance import file_sha256, land_with_report
    from .io.writers import write_json

    if FORMATS[dest.suffix.lower()] == "fbx" and len(fitted.rig.all_clips()) > 1:
        raise InputError(dest, f"FBX carries one clip here and this result has {len(fitted.rig.all_clips())}; "
                               f"export .glb or .usd (one animation per clip)")
    t2 = time.perf_counter()
    with staging_dir(dest) as tmp, _naming(tmp / dest.name, dest):
        staged = tmp / dest.name
        played = _write_and_play(staged, anim, results, fitted.rig, fps)
        timings["write"] = played["seconds_write"]
        timings["measure"] = time.perf_counter() - t2 - played["seconds_write"]
        timings["total"] = time.perf_counter() - t0
        report = _report(staged, dest, outdir, recorded_path, anim, results, fitted, played, skin, fps, timings)
        report.update(state="complete", file_sha256=file_sha256(staged))
        land_with_report(staged, dest, report_path(dest), report, write_json)
        shutil.rmtree(tmp, ignore_errors=True)  # emptied but for what the writers left (FBX's work files)
    return report


@contextlib.contextmanager
def _naming(staged, dest):
    """An ``OSError`` without a file name (a full disk met by a ``write``), or naming the staged
    copy ``staged``, re-raised naming ``dest`` (the file the user asked for)."""
    try:
        yield
    except OSError as exc:
        if exc.filename is not None and os.fspath(exc.filename) != os.fspath(staged):
            raise
        raise OSError(exc.errno, exc.strerror or str(exc), str(dest)) from exc


def _check_float32(anim) -> None:
    """glTF stores float32: coordinates beyond its range (or so small that it flushes them to
    zero) cannot be written faithfully."""
    X = anim.frames
    f32 = np.finfo(np.float32)
    big = float(np.abs(X).max())
    diag = float(np.linalg.norm(X[0].max(axis=0) - X[0].min(axis=0)))
    if not big < float(f32.max) / 16 or not diag > float(f32.tiny) * 2**23:
        raise InputError(anim.source, f"coordinates (largest {big:.3g}, reference size {diag:.3g}) are outside what "
                                      f"glTF's float32 can store; rescale the animation first")


def _fit(anim, results, skin, iterations, stage, overrides, names_path):
    """The rig (:func:`nearrigid.rig.fit_rig.fit_rig`) with part colours and the names asked for."""
    from nearrigid.constants import SKIN_ITERATIONS
    from nearrigid.paper.dual_graph import dual_graph
    from nearrigid.rig.fit_rig import fit_rig

    from .colors import part_colors
    from .io.clips import rig_clips

    _check_float32(anim)
    X, F, labels, vp = anim.frames, anim.faces, results.labels, results.vertex_part
    palette = part_colors(labels, dual_graph(X[0], F).pairs)
    colors = np.where((vp >= 0)[:, None], palette[np.maximum(vp, 0)], UNASSIGNED_GREY)
    stage("fitting the skeleton and the skin")
    fitted = fit_rig(X, F, labels, vp, results.R, results.t, skin=skin, colors=colors,
                     iterations=SKIN_ITERATIONS if iterations is None else int(iterations),
                     progress=stage("smooth skin (SSDR)") if skin == "smooth" else None)
    names = fitted.rig.names if overrides is None else rename_joints(fitted.rig.names, overrides, names_path)
    return replace(fitted, rig=replace(fitted.rig, names=names, clips=rig_clips(anim)))


def _generator() -> str:
    import importlib.metadata as md

    try:
        version = md.version("nearrigid")
    except md.PackageNotFoundError:
        version = "unknown"
    return f"nearrigid {version}"


def _write_and_play(dest, anim, results, rig, fps) -> dict:
    """Write ``rig`` in ``dest``'s format, then play the written file (its own reader per format)."""
    from .export_formats import WRITERS

    fmt = FORMATS[dest.suffix.lower()]
    meta = {"meters_per_unit": float((results.report.get("input") or {}).get("meters_per_unit") or 1.0)}
    played = WRITERS[fmt](dest, anim.frames, anim.faces, results.labels, rig, fps, _generator(),
                          results.vertex_part >= 0, meta)
    return {**played, "format": fmt}


def _report(staged, dest, outdir, recorded_path, anim, results, fitted, played, skin, fps, timings) -> dict:
    size = staged.stat().st_size
    raw = int(anim.n_frames) * int(anim.n_vertices) * 3 * 4
    rig = fitted.rig
    names = list(rig.names)
    return {
        "tool": "nearrigid export",
        "file": str(recorded_path or dest),
        "result": str(Path(recorded_path).parent if recorded_path else outdir),
        "input": anim.source,
        "skin": skin,
        "fps": fps,
        "frames": int(anim.n_frames),
        "format": played["format"],
        "keyframes": played["keyframes"],
        "clips": played["clips"],
        "joints": rig.n_joints,
        "joint_names": names,
        "root": names[int(np.flatnonzero(rig.parents < 0)[0])],
        "parents": [None if p < 0 else names[p] for p in rig.parents],
        "max_children": int(np.bincount(rig.parents[rig.parents >= 0], minlength=1).max(initial=0)),
        "max_influences": played["max_influences"],
        "joint_channels": "rotation only (the root: rotation and translation)",
        "error": played["error"],
        "measured_by": played["measured_by"],
        "rotation_only_rigid_error": fitted.rigid_error,
        "free_rigid_error": fitted.free_error,
        "rigidity_error": results.report.get("rigidity_error"),
        "file_bytes": int(size),
        "raw_cache_bytes": raw,
        "compression_ratio": float(raw / size),
        "axes": played["axes"],
        "timings": timings,
    }


def read_joint_names(path) -> dict:
    """``--joint-names FILE``: a JSON object mapping a part index (``"3"``) or a default joint
    name (``"leg_front.L.2"``) to the name to write; InputError naming the file otherwise."""
    import json

    path = Path(path)
    try:
        doc = json.loads(regular_file(path, "--joint-names").read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(path, "no such file (--joint-names)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(path, f"not a JSON file of joint names ({type(exc).__name__}: {exc})") from None
    if not isinstance(doc, dict) or not all(isinstance(v, str) and v.strip() for v in doc.values()):
        raise InputError(path, 'expected a JSON object {"part index or joint name": "new name", ...}')
    return {str(k): v.strip() for k, v in doc.items()}


def rename_joints(names, overrides: dict, path) -> tuple:
    """``names`` with ``overrides`` applied (keys: index or old name); unknown keys and repeated
    names are refused, naming the file."""
    out = list(names)
    index = {nm: k for k, nm in enumerate(names)}
    for key, new in overrides.items():
        k = int(key) if key.isdigit() else index.get(key)
        if k is None or not 0 <= k < len(out):
            raise InputError(path, f"names no joint {key!r} (joints: 0..{len(out) - 1} or {', '.join(names[:3])}, ...)")
        out[k] = new
    dup = sorted({nm for nm in out if out.count(nm) > 1})
    if dup:
        raise InputError(path, f"gives two joints the name {dup[0]!r}")
    return tuple(out)


def summary_text(report: dict) -> str:
    """Lines the command prints after an export."""
    rig = report.get("rigidity_error")
    rig_text = f" (parts' piecewise-rigid error {rig:.3f})" if isinstance(rig, (int, float)) else ""
    return "\n".join([
        f"wrote {report['file']}: {report['joints']} joints (rotating about fixed pivots below the root, "
        f"{report['root']}), {report['skin']} skin, "
        f"{report['keyframes']} keyframes at {report['fps']:g} fps",
        f"error of the written animation: {report['error']:.3f} (1000 x RMS / bbox diagonal){rig_text}"
        + (f", played by {report['measured_by']}" if report.get("measured_by") else "")
        + f"; rigid skin on these joints {report['rotation_only_rigid_error']:.3f}",
        *([f"  clip {c['name']}: {c['keyframes']} keyframes, error {c['error']:.3f}" for c in report["clips"]]
          if len(report.get("clips") or ()) > 1 else []),
        f"size: {report['file_bytes'] / 1e6:.2f} MB, raw float32 vertex cache {report['raw_cache_bytes'] / 1e6:.2f} MB "
        f"(ratio {report['compression_ratio']:.1f}:1)",
        f"time: {report['timings']['total']:.2f} s; report: {report_path(report['file'])}",
    ])


def export_name(fmt: str = "glb") -> str:
    """The file ``segment`` / ``batch --export FMT`` write in the result folder: ``animation.FMT``."""
    return f"animation.{fmt}"


def check_export(fmt: str, fps) -> None:
    """``--export FMT --fps F`` refused before any work: the rate, and the format's optional dependency."""
    from .export_formats import check

    check_fps(fps)
    if f".{fmt}" not in FORMATS:
        raise InputError("--export", f"expected one of {', '.join(sorted(set(FORMATS.values())))}, got {fmt!r}")
    check(fmt, Path(export_name(fmt)))


def export_into_results(anim, skin: str, fps: float, progress=None, fmt: str = "glb"):
    """``write_results(also=...)`` hook: ``animation.FMT`` and ``animation.FMT.export.json`` in the new result folder."""
    name = export_name(fmt)

    def also(folder: Path, target: Path) -> list[str]:
        from .io.outputs import load_results

        export_animation(folder, folder / name, skin=skin, fps=fps, progress=progress, anim=anim,
                         results=load_results(folder), recorded_path=target / name)
        return [name, report_path(name).name]

    return also
