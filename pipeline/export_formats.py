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


def glb(dest, X, F, labels, rig, fps, generator, used, meta) -> dict:
    from nearrigid.rig.skinning import skinning_error

    from .io.gltf import read_glb, skin_motions, write_glb

    t0 = time.perf_counter()
    write_glb(dest, X[0], F, rig, fps, generator=generator)
    written = time.perf_counter() - t0
    played = read_glb(dest)
    R, t = skin_motions(played)
    error = skinning_error(X, played.joints, played.weights.astype(np.float64), R, t,
                           rest=played.positions.astype(np.float64), used=used)
    return {"seconds_write": written, "error": float(error), "keyframes": int(len(played.times)),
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
    return {"seconds_write": written, "error": float(aligned_error(played["rest"], played["frames"], X, used)),
            "keyframes": int(max(keys) if keys else 0),
            "max_influences": int((np.asarray(rig.skin_weights) > 0).sum(axis=1).max()),
            "measured_by": "Blender's FBX importer (one rigid alignment)",
            "axes": "input coordinates as glTF's +Y up, written by Blender as FBX +Y up, -Z forward"}


WRITERS = {"glb": glb, "usd": usd, "fbx": fbx}
