"""The rig export's file formats: each writes the rig, then plays the written file to measure it.

glTF (``.glb``): our writer, read back by our reader (:func:`pipeline.io.gltf.skin_motions`).
USD (``.usd`` / ``.usda`` / ``.usdc``): UsdSkel (:mod:`pipeline.io.usd_rig`), played by OpenUSD's
own skinning (``UsdSkel.BakeSkinning``). FBX: written by Blender (:mod:`pipeline.io.fbx`) and
played by Blender's FBX importer (:mod:`pipeline.qa.blender_play`; one rigid alignment, since
Blender turns the axes). :data:`pipeline.export_job.FORMATS` maps suffixes to these.
"""

from __future__ import annotations

import tempfile
import time

import numpy as np


def check(fmt: str, dest) -> None:
    """Refuse, before any work, a format whose optional dependency is missing (one line, exit 2)."""
    if fmt == "usd":
        from .io.extras import need

        need("pxr", dest, f"writing {dest.suffix}")
    elif fmt == "fbx":
        from .io.fbx import require_blender

        require_blender(dest)


def played_error(X, played, used) -> float:
    """``1000 * RMS / bbox diagonal`` of played frames ``(T, n, 3)`` (the input's vertex order) against ``X``."""
    from nearrigid.rigidity import bbox_diagonal, per_mille_rms

    X = np.asarray(X, dtype=np.float64)
    use = np.asarray(used, dtype=bool)
    sq = sum(float(((played[k][use] - X[k][use]) ** 2).sum()) for k in range(len(X)))
    return float(per_mille_rms(sq, max(int(use.sum()), 1), len(X), bbox_diagonal(X[0])))


def measure_clips(dest, X, clips, used=None):
    """Play every clip (glTF animation) of the written file against its frames of ``X (T, n, 3)``.

    Returns
    -------
    glb : pipeline.io.gltf.GlbAnimation
        The first animation, as read back.
    error : float
        ``1000 * RMS / bbox diagonal`` over all frames (the reference pose's diagonal).
    per_clip : list of dict
        ``name``, ``frames``, ``keyframes``, ``error`` (the same measure over the clip's frames).
    """
    from nearrigid.rig.skinning import skinning_error
    from nearrigid.rigidity import bbox_diagonal

    from .io.gltf import read_glb, skin_motions

    d0, sq, out, first = bbox_diagonal(X[0]), 0.0, [], None
    for i, clip in enumerate(clips):
        glb = read_glb(dest, animation=i)
        first = glb if first is None else first
        Xc = X[clip.start:clip.stop]
        R_w, t_w = skin_motions(glb)
        e = skinning_error(Xc, glb.joints, glb.weights.astype(np.float64), R_w, t_w,
                           rest=glb.positions.astype(np.float64), used=used) * bbox_diagonal(Xc[0]) / d0
        sq += e * e * len(Xc)
        out.append({"name": clip.name, "frames": int(len(Xc)), "keyframes": int(len(glb.times)), "error": float(e)})
    return first, float(np.sqrt(sq / len(X))), out


def clip_errors(X, played, clips, used) -> list:
    """Per clip: ``name``, ``frames``, ``keyframes``, ``error`` of played frames ``(T, n, 3)`` against ``X``.

    Each clip's error is measured against the reference pose's diagonal, as the overall one.
    """
    from nearrigid.rigidity import bbox_diagonal

    scale = bbox_diagonal(np.asarray(X[0], dtype=np.float64))
    out = []
    for clip in clips:
        Xc = np.asarray(X[clip.start:clip.stop], dtype=np.float64)
        e = played_error(Xc, played[clip.start:clip.stop], used) * bbox_diagonal(Xc[0]) / scale
        out.append({"name": clip.name, "frames": int(len(Xc)), "keyframes": int(len(Xc)), "error": float(e)})
    return out


def glb(dest, X, F, labels, rig, fps, generator, used, meta) -> dict:
    from .io.gltf import write_glb

    t0 = time.perf_counter()
    write_glb(dest, X[0], F, rig, fps, generator=generator)
    written = time.perf_counter() - t0
    played, error, per_clip = measure_clips(dest, X, rig.all_clips(), used=used)
    return {"seconds_write": written, "error": float(error), "clips": per_clip,
            "keyframes": int(sum(c["keyframes"] for c in per_clip)),
            "max_influences": int((played.weights > 0).sum(axis=1).max()),
            "measured_by": "our glTF reader", "axes": "input coordinates written unchanged; glTF reads them as +Y up"}


def usd(dest, X, F, labels, rig, fps, generator, used, meta) -> dict:
    from .io.usd_rig import baked_frames, write_usd_rig

    t0 = time.perf_counter()
    write_usd_rig(dest, X[0], F, labels, rig, fps, meters_per_unit=meta.get("meters_per_unit", 1.0),
                  generator=generator)
    written = time.perf_counter() - t0
    rest, frames, times = baked_frames(dest)
    if len(times) != len(X):
        raise RuntimeError(f"UsdSkel baked {len(times)} samples of {dest}, expected {len(X)}")
    return {"seconds_write": written, "error": played_error(X, frames, used), "keyframes": int(len(times)),
            "clips": clip_errors(X, frames, rig.all_clips(), used),
            "max_influences": int((np.asarray(rig.skin_weights) > 0).sum(axis=1).max()),
            "measured_by": "UsdSkel.BakeSkinning", "axes": "input coordinates written unchanged; upAxis Y"}


def fbx(dest, X, F, labels, rig, fps, generator, used, meta) -> dict:
    from .io.fbx import write_fbx
    from .qa.blender_play import aligned_error, blender_playback

    t0 = time.perf_counter()
    write_fbx(dest, X[0], F, rig, fps, generator=generator)
    written = time.perf_counter() - t0
    with tempfile.TemporaryDirectory(prefix="nearrigid-fbx-") as work:
        played = blender_playback(dest, fps, work)
    keys = sorted(set(played["keyframes"].tolist()))
    error = float(aligned_error(played["rest"], played["frames"], X, used))
    return {"seconds_write": written, "error": error, "keyframes": int(max(keys) if keys else 0),
            "clips": [{"name": c.name, "frames": c.stop - c.start, "keyframes": int(max(keys) if keys else 0),
                       "error": error} for c in rig.all_clips()],
            "max_influences": int((np.asarray(rig.skin_weights) > 0).sum(axis=1).max()),
            "measured_by": "Blender's FBX importer (one rigid alignment)",
            "axes": "input coordinates as glTF's +Y up, written by Blender as FBX +Y up, -Z forward"}


WRITERS = {"glb": glb, "usd": usd, "fbx": fbx}
