"""``nearrigid transfer``: retarget a source animation onto a target mesh and write the result.

Reads the source animation and the target mesh, finds the triangle correspondence (identity for
the same connectivity, Sumner's marker-driven one otherwise, cached on disk), segments the source
into near-rigid parts unless ``plain``, runs :func:`nearrigid.transfer.transfer.transfer` (through
the source posed onto the target, or Lee et al. 2006, Sec. 5, Eq. 9) and writes the result folder as a whole: built in ``OUTDIR.tmp-*`` beside it
and swapped into place in one step by :func:`pipeline.io.atomic.replace_dir` (an earlier result
is replaced only with ``force``), so a failure, a kill at any instant or a rerun never leaves a
mix of old and new frames, nor no folder at all:

``OUTDIR/frames/<target>_from_<source frame>.obj`` (or ``OUTDIR/transferred.npz`` for an ``.npz`` source)
    The target in every source frame, in the target file's vertex and face order, named after
    what they are, e.g. ``camel-05_from_horse-03`` (frame 0 first: the source's reference pose).
``OUTDIR/labels.npy``, ``OUTDIR/labels.txt``, ``OUTDIR/parts.ply``
    Part of every target face (the source's part numbers, carried through the correspondence) and
    the target reference coloured by part. ``OUTDIR/source_labels.npy``: the source segmentation.
    Not written with ``plain``.
``OUTDIR/report.json``
    Inputs, mode, counts, per-part correction angles and timings.
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from pathlib import Path
from typing import Callable

import numpy as np

import nearrigid
from nearrigid.transfer import correspondence as corr
from nearrigid.transfer import transfer as tr
from nearrigid.unit_frame import unit_frame

from .errors import InputError, regular_file
from .io.atomic import staging_dir
from .io.outputs import check_outdir, replace_into, seal
from .io.readers import read_animation, read_mesh
from .units import to_unit

log = logging.getLogger(__name__)

#: Bump when the correspondence algorithm or its defaults change, so old cache files are ignored.
CORRESPONDENCE_CACHE_VERSION = "nearrigid-correspondence-1"


def default_cache_dir() -> Path:
    """``$NEARRIGID_CACHE``, else ``$XDG_CACHE_HOME/nearrigid``, else ``~/.cache/nearrigid``."""
    env = os.environ.get("NEARRIGID_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "nearrigid"


def correspondence_key(source_V, source_F, target_V, target_F, markers) -> str:
    """Hex SHA-256 of both meshes, the markers and the algorithm version (the cache key)."""
    h = hashlib.sha256(CORRESPONDENCE_CACHE_VERSION.encode())
    h.update(repr(corr.DEFAULT_STEPS).encode())
    for a, dt in ((source_V, np.float64), (source_F, np.int64), (target_V, np.float64),
                  (target_F, np.int64), (markers, np.int64)):
        arr = np.ascontiguousarray(a, dtype=dt)
        h.update(repr(arr.shape).encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def read_markers(path) -> np.ndarray:
    """Read a marker file: ``N`` then ``src, tgt`` 0-based vertex pairs per line; ``(N, 2)`` int64."""
    path = Path(path)
    try:
        text = (regular_file(path, "markers") if path.exists() else path).read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise InputError(path, "no such marker file") from None
    except OSError as exc:
        raise InputError(path, f"cannot read marker file ({exc.strerror or exc})") from None
    try:
        return corr.read_markers_text(text, name="markers")
    except nearrigid.InputError as exc:
        raise InputError(path, str(exc).removeprefix("markers: ")) from None


def cached_marker_correspondence(source_V, source_F, target_V, target_F, markers, cache_dir=None,
                                 markers_path=None) -> tuple[np.ndarray, dict]:
    """:func:`nearrigid.transfer.correspondence.marker_correspondence`, cached in a file keyed by the inputs.

    Parameters
    ----------
    source_V : (n_s, 3) float64
    source_F : (m_s, 3) int64
    target_V : (n_t, 3) float64
    target_F : (m_t, 3) int64
    markers : (N, 2) int64
    cache_dir : path, optional
        Default :func:`default_cache_dir`; ``False`` disables caching.
    markers_path : path, optional
        Named in error messages about the markers.

    Returns
    -------
    correspondence : (k, 2) int64
    info : dict
        ``cached`` (bool), ``cache_file`` (str or None), ``seconds``.
    """
    from .io.writers import write_npy

    t0 = time.perf_counter()
    cache_file = None
    if cache_dir is not False:
        key = correspondence_key(source_V, source_F, target_V, target_F, markers)
        cache_file = Path(cache_dir if cache_dir is not None else default_cache_dir()) / f"correspondence-{key[:32]}.npy"
        if cache_file.is_file():
            try:
                C = np.load(cache_file, allow_pickle=False)
                C = tr._as_correspondence(C, len(source_F), len(target_F))
                return C, {"cached": True, "cache_file": str(cache_file), "seconds": time.perf_counter() - t0}
            except (OSError, ValueError) as exc:  # a damaged or foreign file: recompute and replace it
                log.warning("ignoring unreadable correspondence cache %s (%s)", cache_file, exc)
    try:
        C = corr.marker_correspondence(source_V, source_F, target_V, target_F, markers)
    except nearrigid.InputError as exc:
        if markers_path is not None and str(exc).startswith("markers"):
            raise InputError(markers_path, str(exc)) from None
        raise
    if cache_file is not None:
        try:
            write_npy(cache_file, C)
        except OSError as exc:  # caching is an optimisation; a read-only home must not fail the run
            log.warning("could not write correspondence cache %s (%s)", cache_file, exc)
            cache_file = None
    return C, {"cached": False, "cache_file": None if cache_file is None else str(cache_file),
               "seconds": time.perf_counter() - t0}


def _angle_deg(R: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)))


def transfer_animation(source_input, target_mesh_path, outdir, markers=None, plain: bool = False,
                       progress: Callable[[int, int], None] | None = None, *, reference=None,
                       correspondence_mesh=None, source_labels=None, segment_params: dict | None = None,
                       weights: str = "area", translation: str = "rigid", fmt: str | None = None,
                       cache_dir=None, read_progress: Callable[[int, int], None] | None = None,
                       force: bool = False, correction: str = "smooth", point_cache=None, fps: float = 30.0) -> dict:
    """Transfer ``source_input``'s animation onto ``target_mesh_path`` and write ``outdir``.

    Parameters
    ----------
    source_input : path, glob or sequence of paths
        Anything :func:`pipeline.io.readers.read_animation` reads; frame 0 is the source reference.
    target_mesh_path : path
        The target mesh in its reference pose (any pose with ``plain=False``).
    outdir : path
        The result folder, built in a temporary folder beside it and renamed into place at the
        end (the rules of :func:`pipeline.io.outputs.check_outdir`: never an input or inside one;
        an existing non-empty one only with ``force`` and only if it holds earlier results).
    markers : path, optional
        Marker file (``N`` then ``src, tgt`` 0-based vertex pairs per line) for a target whose
        connectivity differs from the source's. Without it the meshes must share faces.
    plain : bool
        Plain Sumner-Popović transfer: no segmentation and no Sec. 5 correction.
    progress : callable ``progress(i, n)``, optional
        After each transferred frame (the CLI passes :func:`pipeline.io.readers.stderr_progress`).
    reference : path, optional
        The source's reference-pose file, passed to ``read_animation``.
    correspondence_mesh : path, optional
        A mesh with the target's connectivity in a pose like the source reference's, used only to
        find the marker correspondence (e.g. ``camel-reference.obj`` when the target is a posed
        camel): nricp matches shapes, so a target far from the source's pose matches badly.
    source_labels : (m_s,) int, optional
        A source segmentation to use instead of running :func:`pipeline.run.segment_animation`.
    segment_params : dict, optional
        Overrides for :class:`nearrigid.paper.segment.SegmentParams`.
    weights, translation : str
        See :func:`nearrigid.transfer.transfer.transfer`.
    fmt : {"obj", "npz"}, optional
        Output format; default ``"npz"`` for an ``.npz`` source, ``"obj"`` otherwise.
    cache_dir : path or False, optional
        Where marker correspondences are cached (default :func:`default_cache_dir`); ``False``
        recomputes every time.
    read_progress : callable ``progress(i, n)``, optional
        While reading the source frames.
    force : bool
        Replace an existing ``outdir`` holding earlier results.
    correction : {"smooth", "parts", "posed", "auto"}
        The Sec. 5 rotations blended across part boundaries, or one rotation per part (Eq. 9 as
        written), or the source's reference posed onto the target through its smooth skin, or
        ``posed`` when the posed source lands on the target and ``smooth`` otherwise; see
        :func:`nearrigid.transfer.transfer.transfer`. Ignored with ``plain``.
    point_cache : path, optional
        Also write the transferred frames as a point cache (``.abc`` / ``.usd*``,
        :func:`pipeline.io.point_cache.write_point_cache`) at ``fps`` samples per second.
    fps : float

    Returns
    -------
    dict
        The report also written to ``outdir/report.json``.

    Raises
    ------
    pipeline.errors.InputError
        Naming the file: unreadable inputs, a marker file that does not fit the meshes (an index
        out of range, a vertex used by two pairs, a count that disagrees with its header), a
        target with other connectivity and no markers, a target in several pieces for the
        correction, a one-frame source for the segmentation.
    pipeline.io.outputs.OutputDirError
        ``outdir`` refused, before any work is done (nothing is written).
    """
    t_start = time.perf_counter()
    timings: dict = {}
    outdir = Path(outdir)
    target_mesh_path = Path(target_mesh_path)
    sources = [source_input] if isinstance(source_input, (str, os.PathLike)) else list(source_input)
    inputs = [*sources, target_mesh_path] + [p for p in (markers, correspondence_mesh, reference) if p is not None]
    final = check_outdir(outdir, inputs, force)  # refused before any work is done
    if point_cache is not None:  # --cache F.abc|.usdc: the same frames as a point cache
        from .io.point_cache import check_cache_destination

        point_cache = check_cache_destination(point_cache)
    if fmt is None:
        fmt = "npz" if len(sources) == 1 and str(sources[0]).lower().endswith(".npz") else "obj"
    if fmt not in ("obj", "npz"):
        raise InputError(outdir, f"unknown output format {fmt!r}; expected 'obj' or 'npz'")

    t0 = time.perf_counter()
    anim = read_animation(source_input, reference=reference, progress=read_progress)
    Vt, Ft = read_mesh(target_mesh_path)
    timings["read"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    C, corr_info = _correspondence(anim, Vt, Ft, target_mesh_path, markers, correspondence_mesh, cache_dir)
    timings["correspondence"] = time.perf_counter() - t0
    labels_s = seg_info = None
    if not plain:
        t0 = time.perf_counter()
        labels_s, seg_info = _source_parts(anim, Vt, Ft, target_mesh_path, correction, source_labels, segment_params)
        timings["segmentation"] = time.perf_counter() - t0

    # Transfer in the source reference's unit frame (one frame for source and target, so the
    # rigid translations keep meaning), written back in the input's units.
    frame = unit_frame(anim.frames[0])
    Xu, Vtu = to_unit(anim.frames, frame, anim.source), to_unit(Vt, frame, target_mesh_path)
    t_info: dict = {}
    used: dict = {}
    frames = frame.from_unit(tr.transfer(Xu, anim.faces, Vtu, Ft, C, source_labels=labels_s, correction=correction,
                                         weights=weights, translation=translation, progress=progress,
                                         timings=t_info, correction_out=used))
    timings["transfer"] = t_info
    timings["transfer_per_frame"] = t_info["solve"] / anim.n_frames
    names = output_frame_names(target_mesh_path, anim.frame_names)
    mode = {"plain": plain, "correction": correction, "weights": weights, "translation": translation, "fmt": fmt}
    report = _write_result(final, outdir, inputs, force, frames, names, Vt, Vtu, Ft, labels_s, used, timings, fmt,
                           lambda files: _report(anim, target_mesh_path, mode, Vt, Ft, corr_info, seg_info, used,
                                                 names, files, timings), t_start,
                           cache=None if point_cache is None else (point_cache, fps))
    log.info("transferred %d frames onto %s in %.2f s", anim.n_frames, target_mesh_path, timings["total"])
    return report


def output_frame_names(target_mesh_path, source_frame_names) -> list[str]:
    """``<target>_from_<source frame>`` for every source frame: what each output frame is, as file names.

    E.g. ``camel-05_from_horse-03`` for the target ``camel-05.obj`` in the source's ``horse-03``.
    Characters a file name should not hold become ``_`` (as :func:`pipeline.io.writers.write_animation`
    writes them), and names equal but for case or such characters (an ``.npz`` source's ``a`` and
    ``A``, ``a b`` and ``a_b``) are told apart by ``-2``, ``-3``, ... in source order, so every
    frame has its own file on a case-insensitive file system too; the report keeps the source names.
    """
    from .io.writers import _UNSAFE

    stem = Path(target_mesh_path).stem
    names = [_UNSAFE.sub("_", f"{stem}_from_{name}") for name in source_frame_names]
    taken = {n.lower() for n in names}
    seen: set = set()
    for t, name in enumerate(names):
        if name.lower() in seen:
            k = 2
            while f"{name}-{k}".lower() in taken:
                k += 1
            names[t] = f"{name}-{k}"
            taken.add(names[t].lower())
            log.info("output frame %d named %s: %s is taken (names differ only in case or unsafe characters)",
                     t, names[t], name)
        seen.add(names[t].lower())
    return names


def _correspondence(anim, Vt, Ft, target_mesh_path, markers, correspondence_mesh, cache_dir):
    """Identity for the same connectivity, else the cached marker correspondence; and its report entry."""
    Fs = anim.faces
    if markers is None:
        if correspondence_mesh is not None:
            raise InputError(correspondence_mesh, "a correspondence mesh is only used with markers")
        if Ft.shape != Fs.shape or not np.array_equal(Ft, Fs):
            raise InputError(target_mesh_path, f"has other connectivity than the source ({len(Vt)} vertices / "
                                               f"{len(Ft)} faces vs {anim.n_vertices} / {anim.n_faces}); give "
                                               f"--markers FILE with source/target vertex pairs")
        C = corr.identity_correspondence(len(Ft))
        return C, {"kind": "identity", "cached": False, "cache_file": None, "pairs": int(len(C))}
    mk = read_markers(markers)
    Vc = Vt
    if correspondence_mesh is not None:
        Vc, Fc = read_mesh(correspondence_mesh)
        if Fc.shape != Ft.shape or not np.array_equal(Fc, Ft):
            raise InputError(correspondence_mesh, f"must have the target's connectivity ({len(Vt)} vertices / "
                                                  f"{len(Ft)} faces), got {len(Vc)} / {len(Fc)}")
    try:
        mk = nearrigid.validate.as_markers(mk, anim.n_vertices, len(Vt))
    except nearrigid.InputError as exc:
        raise InputError(markers, str(exc).removeprefix("markers: ")) from None
    C, info = cached_marker_correspondence(anim.frames[0], Fs, Vc, Ft, mk, cache_dir=cache_dir, markers_path=markers)
    return C, {"kind": "markers", "markers": str(markers), "n_markers": int(len(mk)), "pairs": int(len(C)),
               "correspondence_mesh": None if correspondence_mesh is None else str(correspondence_mesh), **info}


def _source_parts(anim, Vt, Ft, target_mesh_path, correction, source_labels, segment_params):
    """The source's parts (given, or :func:`pipeline.run.segment_animation`) and their report entry."""
    if correction != "posed":
        try:  # before the segmentation: a refused target costs nothing
            tr.require_one_piece(len(Vt), Ft)
        except nearrigid.InputError as exc:
            raise InputError(target_mesh_path, str(exc).removeprefix("target_F: ")) from None
    if source_labels is not None:
        labels_s = nearrigid.validate.as_labels(source_labels, anim.n_faces, "source_labels")
        return labels_s, {"given": True, "parts": int(labels_s.max()) + 1}
    if anim.n_frames < 2:
        raise InputError(anim.source, "the segmentation needs the reference pose and at least one more "
                                      "frame; got 1 frame (use --plain for a plain transfer)")
    from nearrigid import SegmentParams

    from .run import PipelineParams, segment_animation

    # The same coarse-to-fine segmentation as `nearrigid segment`, so large sources stay fast.
    params = PipelineParams(segment=SegmentParams(**(segment_params or {})))
    result = segment_animation(anim, params)
    return result.labels, {"given": False, "parts": result.n_parts, "params": params.to_dict(), "timings": result.timings}


def _write_result(final, outdir, inputs, force, frames, names, Vt, Vtu, Ft, labels_s, used, timings, fmt,
                  make_report, t_start, cache=None) -> dict:
    """Write frames, labels and the report into a fresh folder beside OUTDIR, swapped into place at the end.

    A failure or a rerun never leaves a mix of old and new frames. ``cache``: ``(path, fps)`` of
    a point cache also written (``--cache``).
    """
    from .colors import part_colors
    from .io.writers import write_animation, write_json, write_labels_txt, write_npy, write_ply

    t0 = time.perf_counter()
    with staging_dir(final) as tmp:
        frames_name = "frames" if fmt == "obj" else "transferred.npz"
        written = write_animation(tmp / frames_name, frames, Ft, names, fmt=fmt)
        files = {"frames": str(Path(outdir) / frames_name), "n_frame_files": len(written)}
        if cache is not None:  # --cache F.abc|.usdc: the same frames as a point cache, written atomically
            from .io.point_cache import write_point_cache

            files["point_cache"] = str(write_point_cache(cache[0], frames, Ft, cache[1], name="transferred"))
        if labels_s is not None:
            labels_t = used["target_labels"]
            write_npy(tmp / "labels.npy", labels_t)
            write_labels_txt(tmp / "labels.txt", labels_t)
            write_npy(tmp / "source_labels.npy", labels_s)
            from nearrigid.paper.dual_graph import dual_graph

            colors = part_colors(labels_t, dual_graph(Vtu, Ft).pairs)
            write_ply(tmp / "parts.ply", Vt, Ft, face_colors=colors[labels_t])
            files.update(labels="labels.npy", labels_txt="labels.txt", source_labels="source_labels.npy", parts="parts.ply")
        timings["write"] = time.perf_counter() - t0
        timings["total"] = time.perf_counter() - t_start
        report = seal(tmp, {**make_report(files), "outputs": {"dir": str(final)}}, write_json)
        replace_into(tmp, final, outdir, inputs, force)  # checks OUTDIR again: the run may have taken minutes
    return report


def _report(anim, target_mesh_path, mode, Vt, Ft, corr_info, seg_info, used, names, files, timings) -> dict:
    """The ``report.json`` of a transfer."""
    from .io.recorded_input import input_record

    plain, correction, translation = mode["plain"], mode["correction"], mode["translation"]
    rotations = None if plain else [round(float(a), 3) for a in _angle_deg(used["P"])]
    used_correction = None if plain else used["correction"]
    posed = None
    if used_correction == "posed":
        posed = {"seed_frame": anim.frame_names[used["seed_frame"]], "residual": float(used["pose_residual"])}
    return {
        "command": "transfer",
        "source": anim.source,
        # Where and what the source is, checked by `render` (pipeline.io.recorded_input).
        "source_input": {"content_sha256": anim.digest(), "frames": anim.n_frames, "vertices": anim.n_vertices,
                         "faces": anim.n_faces, **input_record(anim)},
        "target": str(target_mesh_path),
        "mode": "plain" if plain else ("through the source posed onto the target" if used_correction == "posed"
                                       else "variant-pose (Lee et al. 2006, Sec. 5)"),
        "correction": None if plain else correction,
        "correction_used": used_correction,
        "frames": anim.n_frames,
        "frame_names": names,
        "source_frame_names": anim.frame_names,
        "source_mesh": {"vertices": anim.n_vertices, "faces": anim.n_faces},
        "target_mesh": {"vertices": int(len(Vt)), "faces": int(len(Ft))},
        "correspondence": corr_info,
        "segmentation": seg_info,
        "part_rotation_degrees": rotations,
        "posed_source": posed,
        "weights": mode["weights"],
        "translation": translation,
        "translation_note": ("each connected component's vertex centroid follows the source's best rigid motion"
                             if translation == "rigid" else "each connected component's vertex centroid stays "
                                                            "where it is in the target reference"),
        "format": mode["fmt"],
        "files": files,
        "timings": timings,
    }
