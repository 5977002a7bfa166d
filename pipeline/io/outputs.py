"""The result folder of ``nearrigid segment``: written all at once, read back by viewers and batch.

Files in ``OUTDIR``
-------------------
``labels.npy``, ``labels.txt``
    ``(m,)`` int64: the part ``0..K-1`` of every face, in the input's face order (``.txt``: one
    label per line).
``report.json``
    Input summary, parameters, ``K``, per-part faces / area / rigidity error, overall rigidity
    error, seconds per stage, versions (see :mod:`pipeline.report`).
``segments.ply``
    The reference pose (float32 coordinates), vertices and faces in the input's order, with a
    colour per face (``face`` element ``red green blue``, what MeshLab shows) and per vertex
    (the colour of the vertex's part, :func:`nearrigid.vertex_labels`, what Open3D shows).
``rigid.npz``
    ``R (K, T, 3, 3)``, ``t (K, T, 3)``: the best rigid motion of each part from the reference
    pose to each frame, ``x_t ~= R[k, t] @ x_0 + t[k, t]`` (the rigid-skinning approximation);
    ``vertex_part (n,)`` the part each vertex follows (``-1``: in no face); ``frame_names (T,)``.
``deformation.npz``
    ``pairs (E, 2)`` adjacent faces of the input mesh, ``D (E,)`` Eq. 4 deformation distance,
    ``face_deformation (m,)`` the largest ``D_ij`` of each face (the Fig. 2a heat map),
    ``D_computed ()`` bool (False when the fine ``D`` was not computed: simplified and
    ``--no-refine``; the coarse ``D`` in ``coarse.npz`` is then the one to show),
    ``feature_faces`` / ``feature_offsets (K+1,)``: part ``k``'s feature faces are
    ``feature_faces[feature_offsets[k]:feature_offsets[k+1]]``.
``coarse.npz`` (only when the mesh was simplified)
    ``frames (T, nc, 3)``, ``faces (mc, 3)``, ``labels (mc,)`` the coarse segmentation,
    ``coarse_of_face (m,)`` the coarse face each input face took its label from,
    ``vertex_map (n,)`` input vertex -> coarse vertex (``-1``: none), and the coarse
    ``pairs``, ``D``, ``face_deformation``, ``deformable (mc,)``, ``feature_faces`` /
    ``feature_offsets``.
``parts/`` (with ``part_meshes=True``)
    ``part_XX.ply``: part ``XX``'s faces with only the vertices they use (renumbered in order of
    original index), in the part's colour; ``parts/index.npz``: ``vertex_ids`` /
    ``vertex_offsets`` and ``face_ids`` / ``face_offsets`` (flat + offsets, part by part) map each
    part mesh's vertices and faces back to the input's.

Atomicity
---------
Everything is written into a fresh, locked ``OUTDIR.tmp-<pid>-<hex>`` beside ``OUTDIR`` and put
in place by :func:`pipeline.io.atomic.replace_dir`: on Linux one ``renameat2(RENAME_EXCHANGE)``
swaps it with an existing ``OUTDIR`` and the old results are deleted afterwards, so at every
instant ``OUTDIR`` holds the old complete results or the new ones, whenever the process is
killed. A failure before the swap leaves the old results untouched. Siblings left by a killed
run are cleaned up (or a moved-aside ``OUTDIR.old-*`` restored) by the next run, which says so in
one line (:func:`pipeline.io.atomic.recover`). Inputs are only ever read.

Ownership
---------
``report.json`` lists every file with its size and the marker ``.nearrigid-result`` is written
last (:func:`pipeline.io.outdir.seal`); an existing ``OUTDIR`` is replaced only with ``force`` and
only if it holds nothing but what such a listing names, and only those files are deleted
(:func:`pipeline.io.outdir.owned_files`, :func:`replace_into`).
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import numpy as np

import nearrigid

from ..report import build_report
from .atomic import replace_dir, staging_dir
from .outdir import OutputDirError, adopt, check_outdir, owned_files, seal  # noqa: F401 (re-exported)
from .results import REQUIRED_FILES, CoarseResults, Results, load_results, result_colors  # noqa: F401 (re-exported)
from .writers import write_json, write_labels_txt, write_npy, write_npz, write_ply

log = logging.getLogger(__name__)


#: Colour of vertices that belong to no face.
UNASSIGNED_COLOR = (0.5, 0.5, 0.5)


# ------------------------------------------------------------------------------ writing


def _flat(groups, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat ``int64`` values and ``(count + 1,)`` offsets of a sequence of index arrays."""
    groups = [np.asarray(g, dtype=np.int64).reshape(-1) for g in groups]
    groups += [np.zeros(0, dtype=np.int64)] * max(0, count - len(groups))
    sizes = np.array([len(g) for g in groups], dtype=np.int64)
    offsets = np.concatenate(([0], np.cumsum(sizes))).astype(np.int64)
    flat = np.concatenate(groups) if groups else np.zeros(0, dtype=np.int64)
    return flat.astype(np.int64), offsets


def _vertex_colors(vertex_part: np.ndarray, colors: np.ndarray) -> np.ndarray:
    out = np.tile(np.asarray(UNASSIGNED_COLOR, dtype=np.float64), (len(vertex_part), 1))
    ok = vertex_part >= 0
    out[ok] = colors[vertex_part[ok]]
    return out


def _write_parts(folder: Path, V, F, labels, colors) -> list[str]:
    K = len(colors)
    order = np.argsort(labels, kind="stable")
    face_offsets = np.concatenate(([0], np.cumsum(np.bincount(labels, minlength=K)))).astype(np.int64)
    width = max(2, len(str(K - 1)))
    vertex_ids, names = [], []
    for k in range(K):  # one mesh per part: a loop over parts, each step vectorised
        fk = order[face_offsets[k]:face_offsets[k + 1]]
        vids, local = np.unique(F[fk], return_inverse=True)
        local = local.reshape(-1, 3)
        vertex_ids.append(vids)
        name = f"part_{k:0{width}d}.ply"
        col = np.tile(colors[k], (len(vids), 1))
        write_ply(folder / name, V[vids], local, face_colors=np.tile(colors[k], (len(fk), 1)), vertex_colors=col)
        names.append(name)
    flat_v, voff = _flat(vertex_ids, K)
    write_npz(folder / "index.npz", {"vertex_ids": flat_v, "vertex_offsets": voff,
                                     "face_ids": order.astype(np.int64), "face_offsets": face_offsets})
    return names + ["index.npz"]


def _write_all(folder: Path, anim, result, params, part_meshes: bool) -> tuple[list[str], np.ndarray, np.ndarray]:
    V0, F = anim.frames[0], anim.faces
    labels = np.asarray(result.labels, dtype=np.int64)
    K = int(labels.max()) + 1
    colors = result_colors(labels, result.pairs)
    vertex_part = nearrigid.vertex_labels(V0, F, labels)

    write_npy(folder / "labels.npy", labels)
    write_labels_txt(folder / "labels.txt", labels)
    write_ply(folder / "segments.ply", V0, F, face_colors=colors[labels],
              vertex_colors=_vertex_colors(vertex_part, colors))
    write_npz(folder / "rigid.npz", {
        "R": np.asarray(result.R, dtype=np.float64),
        "t": np.asarray(result.t, dtype=np.float64),
        "vertex_part": vertex_part,
        "frame_names": np.array(anim.frame_names, dtype=str),
    })
    feat, feat_off = _flat(result.feature_faces, K)
    coarse = result.coarse
    write_npz(folder / "deformation.npz", {
        "pairs": np.asarray(result.pairs, dtype=np.int64),
        "D": np.asarray(result.D, dtype=np.float64),
        "face_deformation": np.asarray(result.face_deformation, dtype=np.float64),
        # run.py leaves the fine D at zero when it simplified and did not refine.
        "D_computed": np.array(bool(coarse is None or getattr(params, "refine", True))),
        "feature_faces": feat,
        "feature_offsets": feat_off,
    })
    files = ["labels.npy", "labels.txt", "segments.ply", "rigid.npz", "deformation.npz"]
    if coarse is not None:
        seg = result.segmentation
        cl = np.asarray(result.coarse_labels, dtype=np.int64)
        cfeat, cfeat_off = _flat(seg.feature_faces, int(cl.max()) + 1)
        write_npz(folder / "coarse.npz", {
            "frames": np.asarray(coarse.frames, dtype=np.float64),
            "faces": np.asarray(coarse.faces, dtype=np.int64),
            "labels": cl,
            "coarse_of_face": np.asarray(result.coarse_of_face, dtype=np.int64),
            "vertex_map": np.asarray(coarse.vertex_map, dtype=np.int64),
            "pairs": np.asarray(seg.pairs, dtype=np.int64),
            "D": np.asarray(seg.D, dtype=np.float64),
            "face_deformation": np.asarray(seg.face_deformation, dtype=np.float64),
            "deformable": np.asarray(seg.deformable, dtype=bool),
            "feature_faces": cfeat,
            "feature_offsets": cfeat_off,
        })
        files.append("coarse.npz")
    if part_meshes:
        files += [f"parts/{n}" for n in _write_parts(folder / "parts", V0, F, labels, colors)]
    return files, colors, vertex_part


def write_results(outdir, anim, result, params, part_meshes: bool = False, force: bool = False,
                  extra_report: dict | None = None, inputs=None, also=None, progress=None) -> Path:
    """Write a segmentation's result folder atomically (see the module docstring for the files).

    Parameters
    ----------
    outdir : str or os.PathLike
        The result folder; its parent is created if needed.
    anim : pipeline.animation.Animation
        The input animation (``frames (T, n, 3)``, ``faces (m, 3)``).
    result : pipeline.run.PipelineResult
        ``segment_animation(anim, params)``.
    params : pipeline.run.PipelineParams
    parts : bool
        Also write ``parts/`` (one mesh per part).
    force : bool
        Replace an existing non-empty ``OUTDIR`` holding earlier results (see :func:`check_outdir`).
    extra_report : dict, optional
        Added to ``report.json`` at the top level; a ``"timings"`` entry is merged into the
        report's timings instead (e.g. ``{"timings": {"read": 0.8}, "command": [...]}``).
    inputs : path, pattern or sequence, optional
        The input paths, so an ``OUTDIR`` that is or contains an input is refused; default
        ``anim.source`` when it names an existing path.
    also : callable, optional
        ``also(folder, target) -> list of str``: writes more files into the temporary ``folder``
        (a complete result folder by then, ``report.json`` included) that will become
        ``target``, and returns their names; they are listed in ``report.json`` and swapped in
        with the rest, so a failure leaves no ``OUTDIR`` (``segment --export``).
    progress : callable, optional
        ``progress(i, 3)``: after the result files, the report built, the report written (a bar for the CLI).

    Returns
    -------
    Path
        The result folder (symbolic links resolved).

    Raises
    ------
    OutputDirError
        ``OUTDIR`` refused (nothing is written).
    OSError
        Writing failed (the temporary folder is removed; an old ``OUTDIR`` is left as it was).
    """
    if inputs is None and anim.source and os.path.exists(anim.source):
        inputs = [anim.source]
    target = check_outdir(outdir, inputs, force)
    extra = dict(extra_report or {})
    extra_timings = dict(extra.pop("timings", {}) or {})

    tick = progress if progress is not None else (lambda i, n: None)
    t0 = time.perf_counter()
    with staging_dir(target) as tmp:
        tick(0, 3)
        files, colors, vertex_part = _write_all(tmp, anim, result, params, part_meshes)
        tick(1, 3)
        timings = {**extra_timings, **result.timings, "write": time.perf_counter() - t0}
        report = build_report(anim, result, params, timings, colors=colors, vertex_part=vertex_part)
        tick(2, 3)
        report.update(extra)
        report["outputs"] = {"dir": str(target), "files": ["report.json"] + files}
        write_json(tmp / "report.json", report)
        tick(3, 3)  # before ``also``, which draws its own stages
        if also is not None:
            also(tmp, target)
        seal(tmp, report, write_json)  # every file listed, then the marker
        replace_into(tmp, target, outdir, inputs, force)
    log.info("wrote %s (%d files) in %.2f s", target, len(files) + 1, time.perf_counter() - t0)
    return target


def replace_into(tmp: Path, target: Path, outdir, inputs, force: bool) -> None:
    """Swap the sealed ``tmp`` in for ``target``, deleting only what nearrigid wrote there.

    ``OUTDIR`` is checked again (the run may have taken minutes since the first check); the new
    folder takes an existing ``OUTDIR``'s mode and owner.
    """
    check_outdir(outdir, inputs, force)
    owned = None
    if os.path.isdir(target):
        adopt(tmp, target)
        owned = owned_files(target, outdir) if os.listdir(target) else []
    replace_dir(tmp, target, owned=owned)
