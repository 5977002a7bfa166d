"""Blender (``bpy``, Blender as a Python module) imports a file and plays it, headless.

``python -m pipeline.qa.blender_play FILE OUT.npz FPS [ANIMATION]`` imports FILE with Blender's
own importer by its suffix (.glb / .gltf, .fbx, .usd / .usda / .usdc, .abc) and writes ``rest (n, 3)``
(the imported mesh's vertices), ``frames (T, n, 3)`` (the evaluated mesh in world coordinates at
every frame of the action — for a glTF, of its animation ANIMATION, an index or a name, default
the first — or of the scene's frame range for a point cache) and ``keyframes (c,)`` (keyframe
points of every animation curve; empty for a point cache), ``curve_paths (c,)`` (their data paths,
``pose.bones["NAME"].location``) and ``curve_spans (c,)`` (max - min of their key values). The export
tests and ``scripts/bench_export`` run it in a separate process, so Blender's own start-up and
any crash stay out of theirs; nothing in ``pipeline`` imports it.
"""

import sys

import numpy as np

from pipeline.io.fbx import blender_python  # noqa: F401  (the interpreter; kept importable from here)


def fcurves(action):
    if getattr(action, "layers", None):  # Blender >= 4.4: layered actions
        for layer in action.layers:
            for strip in layer.strips:
                for bag in strip.channelbags:
                    yield from bag.fcurves
    else:
        yield from action.fcurves


def import_file(path):
    """Blender's importer for ``path``'s suffix; returns the animated mesh object."""
    import bpy

    suffix = path.lower().rsplit(".", 1)[-1]
    if suffix in ("glb", "gltf"):
        bpy.ops.import_scene.gltf(filepath=path)
    elif suffix == "fbx":
        bpy.ops.import_scene.fbx(filepath=path)
    elif suffix in ("usd", "usda", "usdc"):
        bpy.ops.wm.usd_import(filepath=path, import_skeletons=True, set_frame_range=True)
    elif suffix == "abc":
        bpy.ops.wm.alembic_import(filepath=path, set_frame_range=True)
    else:
        raise ValueError(f"no Blender importer for {path}")
    kinds = ("ARMATURE", "MESH_SEQUENCE_CACHE")
    return next(o for o in bpy.data.objects if o.type == "MESH" and any(m.type in kinds for m in o.modifiers))


def animation_name(path, animation) -> str:
    """The name of the glTF animation ``animation`` (an index or a name) in the GLB at ``path``."""
    import json
    import struct

    with open(path, "rb") as f:
        data = f.read()
    size, _ = struct.unpack_from("<II", data, 12)
    names = [a.get("name", "") for a in json.loads(data[20:20 + size]).get("animations", [])]
    if isinstance(animation, str) and not animation.lstrip("-").isdigit():
        if animation not in names:
            raise SystemExit(f"{path}: no animation {animation!r} (it has {names})")
        return animation
    return names[int(animation)]


def play_action(name):
    """Make the glTF animation ``name`` the armature's action, the other clips' NLA tracks muted."""
    import bpy

    action = bpy.data.actions[name]
    for obj in bpy.data.objects:
        ad = obj.animation_data
        if obj.type != "ARMATURE" or ad is None:
            continue
        for track in ad.nla_tracks:
            track.mute = True
        ad.action = action
    return action


def main(path, out, fps, animation="0"):
    import bpy

    from pipeline.io.fbx import set_fps

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    set_fps(scene, fps)
    mesh = import_file(path)
    glb = path.lower().endswith((".glb", ".gltf")) and len(bpy.data.actions) > 0
    action = play_action(animation_name(path, animation)) if glb else next(iter(bpy.data.actions), None)
    curves = list(fcurves(action)) if action is not None else []
    keys = np.array([len(fc.keyframe_points) for fc in curves], dtype=np.int64)
    paths = np.array([fc.data_path for fc in curves], dtype=str)
    spans = np.array([np.ptp([kp.co[1] for kp in fc.keyframe_points]) if len(fc.keyframe_points) else 0.0
                      for fc in curves], dtype=np.float64)
    if action is not None:
        first, last = (int(round(f)) for f in action.frame_range)
    else:
        first, last = scene.frame_start, scene.frame_end
    n = len(mesh.data.vertices)
    rest = np.empty(n * 3)
    mesh.data.vertices.foreach_get("co", rest)
    W0 = np.array(mesh.matrix_world)  # the rest mesh in world coordinates, as the frames
    rest = rest.reshape(-1, 3) @ W0[:3, :3].T + W0[:3, 3]
    frames = []
    for f in range(first, last + 1):
        scene.frame_set(f)
        depsgraph = bpy.context.evaluated_depsgraph_get()
        ev = mesh.evaluated_get(depsgraph)
        m = ev.to_mesh()
        co = np.empty(len(m.vertices) * 3)
        m.vertices.foreach_get("co", co)
        W = np.array(ev.matrix_world)
        co = co.reshape(-1, 3) @ W[:3, :3].T + W[:3, 3]
        ev.to_mesh_clear()
        frames.append(co)
    np.savez(out, rest=rest, frames=np.array(frames), keyframes=keys, first=first, last=last,
             curve_paths=paths, curve_spans=spans)


def blender_playback(path, fps: float, workdir, timeout: float = 600, animation: int | str = 0) -> dict:
    """Play ``path`` in Blender in a child process; ``{"rest", "frames", "keyframes", "curve_paths",
    "curve_spans"}`` arrays.

    ``animation``: the glTF animation (clip) to play, by index or name (default the first).

    The child is :func:`blender_python` (bpy pins numpy < 2, so it lives in a venv of its own)
    running this module; it imports nothing of ours beyond it.
    """
    import os
    import subprocess
    import tempfile
    from pathlib import Path

    python = blender_python()
    if not python.is_file():
        raise RuntimeError(f"no Blender Python at {python}: run scripts/_client_tools.sh (it installs bpy there)")
    fd, out = tempfile.mkstemp(suffix=".npz", dir=workdir)
    os.close(fd)
    root = Path(__file__).resolve().parents[2]
    try:
        proc = subprocess.run([str(python), "-m", "pipeline.qa.blender_play", str(Path(path).resolve()), out, str(float(fps)),
                               str(animation)],
                              capture_output=True, text=True, timeout=timeout, cwd=root)
        if proc.returncode != 0:
            raise RuntimeError(f"Blender could not play {path}: {proc.stderr.strip()[-2000:]}")
        with np.load(out) as d:
            return {k: d[k] for k in ("rest", "frames", "keyframes", "curve_paths", "curve_spans")}
    finally:
        os.unlink(out)


def aligned_error(rest, frames, X, used=None, first: int = 0, reference=None) -> float:
    """The export's ``1000 * RMS / bbox diagonal`` of Blender's frames against the input ``X (T, n, 3)``.

    Blender turns glTF's +Y up into its +Z up and may order vertices its own way: one rigid map
    (Kabsch) takes its rest mesh onto ``X[0]``, then each input vertex is paired with the nearest
    mapped rest vertex. Raises ValueError when the pairing is not one to one. ``first = 1``
    leaves the reference frame out of the sum (the convention of Dem Bones' figures).
    ``reference (n, 3)``: the bind pose when ``X`` is one clip of several (the rest mesh is
    mapped onto it and its diagonal is the scale); default ``X[0]``.
    """
    from scipy.spatial import cKDTree

    from nearrigid.rigidity import fit_rigid_motions

    X = np.asarray(X, dtype=np.float64)
    rest = np.asarray(rest, dtype=np.float64)
    P = X[0] if reference is None else np.asarray(reference, dtype=np.float64)
    if rest.shape != P.shape or len(frames) != len(X):
        raise ValueError(f"Blender played {len(frames)} frames of {len(rest)} vertices, expected {X.shape[:2]}")
    R, t = fit_rigid_motions(np.stack([rest, P]), np.zeros(len(rest), dtype=np.int64), 1)
    A, b = R[0, 1], t[0, 1]
    diag = float(np.linalg.norm(P.max(0) - P.min(0)))
    dist, order = cKDTree(rest @ A.T + b).query(P)
    if dist.max() > 1e-5 * diag or len(np.unique(order)) != len(order):
        raise ValueError("Blender's vertices do not pair one to one with the input's")
    use = np.ones(len(rest), dtype=bool) if used is None else np.asarray(used, dtype=bool)
    sq = sum(float(((frames[k][order] @ A.T + b - X[k])[use] ** 2).sum()) for k in range(first, len(X)))
    return 1000.0 * np.sqrt(sq / (3 * use.sum() * (len(X) - first))) / diag


def rest_alignment(rest, reference) -> np.ndarray:
    """The ``(3, 3)`` rotation of the rigid map from Blender's rest mesh onto ``reference``."""
    from nearrigid.rigidity import fit_rigid_motions

    R, _ = fit_rigid_motions(np.stack([np.asarray(rest, float), np.asarray(reference, float)]),
                             np.zeros(len(rest), dtype=np.int64), 1)
    return R[0, 1]


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], float(sys.argv[3]), *sys.argv[4:5])
