"""``report.json`` of a segmentation, and the short summary the command line prints.

The report is plain JSON (:func:`pipeline.io.writers.write_json` turns numpy values into numbers and
non-finite floats into ``null``). Keys, in order:

``report_version``, ``tool``, ``created``
    Schema version (bumped when a key changes meaning), ``"nearrigid segment"``, UTC time.
``input``
    ``source`` (as given), ``frame_names``, ``content_sha256``
    (:meth:`pipeline.animation.Animation.digest`: the frames and faces as read), ``paths``
    (absolute), ``faces_sha256`` / ``reference_sha256`` (:mod:`pipeline.io.recorded_input`), and
    :func:`pipeline.info.mesh_info` of the input.
``clips``
    The clips the input was put together from (:mod:`pipeline.io.clips`), in frame order:
    ``name``, ``source``, ``inputs`` / ``reference`` (absolute, what ``export`` reads again),
    ``start``, ``stop``, ``frames``, ``content_sha256`` of the clip as read, ``scale`` (the factor
    taking it into the first clip's units). Absent for an input read as one animation (batch).
    For an Alembic or USD input also ``cache`` under ``input``
    (:attr:`pipeline.animation.Animation.metadata`: the mesh read, times or time codes, fps, up
    axis, metres per unit).
``parameters``
    Every parameter that decided the result, :meth:`pipeline.run.PipelineParams.to_dict`.
``n_parts``, ``rigidity_error``
    ``K`` and the overall Kavan et al. 2010 error (:func:`nearrigid.rigidity_error`:
    ``1000 * RMS / bbox diagonal``).
``parts``
    One entry per part ``k = 0..K-1``: ``faces``, ``vertices`` (vertices assigned to the part by
    :func:`nearrigid.vertex_labels`), ``area`` (reference pose, input units; ``null`` when
    float64 cannot hold it, as at 1e200 units) and ``area_fraction``,
    ``feature_faces``, ``rigidity_error``, ``color`` (``#rrggbb``, as in ``segments.ply``).
``coarse``
    ``faces``, ``vertices`` of the coarse mesh the segmentation ran on, or ``null`` when the
    input was segmented as it is.
``segmentation``
    Counts from :attr:`nearrigid.Segmentation.info` (features, partitions, iterations...).
``part_count``
    ``history`` (rigidity error against K along the split / merge search, on ``history_mesh``),
    ``final``; with ``--max-error``, ``max_error``: :class:`pipeline.max_error.MaxErrorCheck`
    (the bound, the error on the original mesh, the searches it took, the lowest error of one
    merge fewer).
``timings``
    Seconds per stage: ``read``, ``simplify``, ``segment`` (and its ``segment.*`` sub-stages),
    ``propagate``, ``refine``, ``rigid_fits``, ``write``, ``total`` (the stages that ran).
``versions``, ``machine``
    Python and package versions (``null`` when not installed), platform and CPU count.
``outputs``
    Added by :func:`pipeline.io.outputs.write_results`: the result folder and its files.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform

import numpy as np

import nearrigid
from nearrigid.unit_frame import unit_frame

from .info import mesh_info
from .io.recorded_input import input_record

REPORT_VERSION = 1

#: Distribution names whose versions the report records.
PACKAGES = ("numpy", "scipy", "libigl", "open3d", "fast-simplification", "nearrigid")


def package_versions() -> dict:
    """``{"python": ..., "<package>": version or None}`` without importing the packages."""
    from importlib import metadata

    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def machine_info() -> dict:
    """Platform string, machine type, CPU count (and the CPUs this process may use, on Linux)."""
    info = {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
    }
    if hasattr(os, "sched_getaffinity"):
        info["cpus_available"] = len(os.sched_getaffinity(0))
    return info


def _hex(rgb) -> str:
    r, g, b = (int(round(float(c) * 255)) for c in rgb[:3])
    return f"#{r:02x}{g:02x}{b:02x}"


def face_areas(V, F) -> np.ndarray:
    """``(m,)`` triangle areas of ``V[F]``."""
    tri = np.asarray(V, dtype=np.float64)[np.asarray(F, dtype=np.int64)]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def build_report(anim, result, params, timings: dict | None = None, colors=None, vertex_part=None) -> dict:
    """Everything ``report.json`` says about one segmentation (see the module docstring).

    Parameters
    ----------
    anim : pipeline.animation.Animation
        The input animation (``frames (T, n, 3)``, ``faces (m, 3)``).
    result : pipeline.run.PipelineResult
        Its segmentation (``labels (m,)``, ``rigidity``, ``feature_faces``, ``coarse`` ...).
    params : pipeline.run.PipelineParams
        The parameters that produced ``result``.
    timings : dict, optional
        Seconds per stage; default ``result.timings``. Pass the merged dict including ``read``
        and ``write`` to have them reported; ``total`` is added when missing (sum of the
        top-level stages, i.e. the keys without a dot).
    colors : (K, 3) float64 in [0, 1], optional
        Part colours, recorded as ``#rrggbb`` per part.
    vertex_part : (n,) int64, optional
        :func:`nearrigid.vertex_labels` of the reference pose and ``result.labels``, when the
        caller has it already (``write_results`` does); computed otherwise.

    Returns
    -------
    dict
        JSON-ready (numpy values are converted by :func:`pipeline.io.writers.write_json`).
    """
    labels = np.asarray(result.labels, dtype=np.int64)
    K = int(labels.max()) + 1
    V0, F = anim.frames[0], anim.faces
    # Areas summed in the reference's unit frame (they overflow at 1e160 units and underflow at
    # 1e-160) and scaled back; one not representable in the input's units is reported as null.
    frame = unit_frame(V0)
    area = face_areas(frame.to_unit(V0), F)
    part_area_unit = np.bincount(labels, weights=area, minlength=K)
    total_area = float(area.sum())
    with np.errstate(over="ignore", under="ignore"):
        part_area = part_area_unit * frame.scale * frame.scale
    part_area[(part_area < np.finfo(np.float64).tiny) & (part_area_unit > 0)] = np.nan  # underflow, or subnormal digits
    part_faces = np.bincount(labels, minlength=K)
    if vertex_part is None:
        vertex_part = nearrigid.vertex_labels(V0, F, labels)
    vertex_part = np.asarray(vertex_part, dtype=np.int64)
    part_vertices = np.bincount(vertex_part[vertex_part >= 0], minlength=K)
    per_part_error = np.asarray(result.rigidity.per_part, dtype=np.float64)
    n_features = [int(len(f)) for f in result.feature_faces] + [0] * max(0, K - len(result.feature_faces))

    parts = []
    for k in range(K):  # one entry per part (a few dozen), not per face
        entry = {
            "part": k,
            "faces": int(part_faces[k]),
            "vertices": int(part_vertices[k]),
            "area": float(part_area[k]),
            "area_fraction": float(part_area_unit[k] / total_area) if total_area > 0 else None,
            "feature_faces": n_features[k],
            "rigidity_error": float(per_part_error[k]) if k < len(per_part_error) else None,
        }
        if colors is not None:
            entry["color"] = _hex(colors[k])
        parts.append(entry)

    timings = dict(result.timings if timings is None else timings)
    if "total" not in timings:
        timings["total"] = float(sum(v for k, v in timings.items() if "." not in k))

    coarse = result.coarse
    return {
        "report_version": REPORT_VERSION,
        "tool": "nearrigid segment",
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "input": {"source": anim.source, "frame_names": list(anim.frame_names), "content_sha256": anim.digest(),
                  **input_record(anim), **mesh_info(anim), **({"cache": dict(anim.metadata)} if anim.metadata else {})},
        **({"clips": [c.to_dict() for c in anim.clips]} if anim.clips else {}),
        "parameters": params.to_dict(),
        "n_parts": K,
        "rigidity_error": float(result.rigidity.overall),
        "parts": parts,
        "coarse": None if coarse is None else {
            "faces": int(len(coarse.faces)),
            "vertices": int(coarse.frames.shape[1]),
            "positions": getattr(coarse, "positions", None),
        },
        "segmentation": dict(getattr(result.segmentation, "info", {}) or {}),
        "part_count": _part_count(result, K),
        "timings": {k: float(v) for k, v in timings.items()},
        "versions": package_versions(),
        "machine": machine_info(),
    }


def _part_count(result, K: int) -> dict:
    """Rigidity error against K along the refinement's split / merge search (the mesh it ran on)."""
    history = [{"parts": int(k), "rigidity_error": float(e)} for k, e in getattr(result, "part_history", []) or []]
    out = {
        "history": history,
        "history_mesh": "coarse" if result.coarse is not None else "original",
        "final": {"parts": K, "rigidity_error": float(result.rigidity.overall)},
    }
    check = getattr(result, "max_error_check", None)
    if check is not None:
        out["max_error"] = check.to_dict()
    return out


#: A part covering at least this fraction of the surface whose rigidity error is at most the
#: median part's gets a note: it stays whole because it moves rigidly in this clip (an elephant's
#: trunk that barely moves), not because the method missed it.
LARGE_PART_AREA = 0.2


def rigid_large_parts(area_fraction, errors) -> list[str]:
    """Note lines for large parts that move rigidly, e.g. ``"part 3: 35 % of the area, ..."``.

    Parameters
    ----------
    area_fraction : (K,) float64
        Each part's share of the surface area.
    errors : (K,) float64
        Each part's rigidity error.
    """
    a = np.asarray(area_fraction, dtype=np.float64)
    e = np.asarray(errors, dtype=np.float64)
    ok = np.isfinite(a) & np.isfinite(e)
    if len(a) < 2 or not ok.any():
        return []
    median = float(np.median(e[ok]))
    return [f"part {k}: {100 * a[k]:.0f} % of the area, moves rigidly in this clip \u2014 not split"
            for k in np.flatnonzero(ok & (a >= LARGE_PART_AREA) & (e <= median)).tolist()]


def summary_text(report: dict, outdir=None) -> str:
    """The few lines ``nearrigid segment`` prints: K, faces, rigidity error, stage times, files.

    Parameters
    ----------
    report : dict
        As built by :func:`build_report` (with ``outputs`` once written).
    outdir : str or os.PathLike, optional
        Folder name to show instead of ``report["outputs"]["dir"]`` (e.g. as the user typed it).

    Returns
    -------
    str
        Lines joined by ``\\n``, no trailing newline.
    """
    inp = report["input"]
    coarse = report.get("coarse")
    lines = [
        f"{inp['source']}: {inp['frames']} frames, {inp['vertices']} vertices, {inp['faces']} faces"
        + (f" (segmented at {coarse['faces']} faces)" if coarse else ""),
        f"{report['n_parts']} near-rigid parts, rigidity error {report['rigidity_error']:.3f} "
        f"(1000 x RMS / bbox diagonal)",
    ]
    parts = report.get("parts") or []
    if parts:
        faces = sorted(p["faces"] for p in parts)
        errs = [p["rigidity_error"] for p in parts if p.get("rigidity_error") is not None]
        lines.append(
            f"part sizes {faces[0]}..{faces[-1]} faces (median {int(np.median(faces))})"
            + (f", worst part error {max(errs):.3f}" if errs else "")
        )
        lines += rigid_large_parts([np.nan if p.get("area_fraction") is None else p["area_fraction"] for p in parts],
                                   [np.nan if p.get("rigidity_error") is None else p["rigidity_error"] for p in parts])
    t = report.get("timings", {})
    # Top-level stages in the order they ran (the dict's order), reading first and writing last.
    stages = [k for k in t if "." not in k and k != "total"]
    stages = [k for k in ("read",) if k in stages] + [k for k in stages if k not in ("read", "write")] + \
        [k for k in ("write",) if k in stages]
    if stages:
        timing = ", ".join(f"{k} {t[k]:.2f}" for k in stages)
        total = t.get("total")
        lines.append(f"time (s): {timing}" + (f"; total {total:.2f}" if total is not None else ""))
    out = report.get("outputs")
    if out:
        where = os.fspath(outdir) if outdir is not None else out["dir"]
        top, sub = [], {}
        for f in out["files"]:
            head, sep, _ = f.partition("/")
            if sep:
                sub[head] = sub.get(head, 0) + 1
            else:
                top.append(f)
        names = top + [f"{d}/ ({k} files)" for d, k in sub.items()]
        lines.append(f"results in {where.rstrip('/')}/: {', '.join(names)}")
    return "\n".join(lines)
