"""Blender (``bpy``, Blender as a Python module) imports a .glb and plays its action, headless.

``python -m pipeline.qa.blender_play FILE.glb OUT.npz FPS`` writes ``rest (n, 3)`` (the imported mesh's
vertices), ``frames (T, n, 3)`` (the evaluated, skinned mesh in world coordinates at every frame
of the action), ``keyframes (c,)`` (keyframe points of every animation curve), ``curve_paths (c,)``
(their data paths, ``pose.bones["NAME"].location``) and ``curve_spans (c,)`` (max - min of their
key values). The export
tests and ``scripts/bench_export`` run it in a separate process, so Blender's own start-up and
any crash stay out of theirs; nothing in ``pipeline`` imports it.
"""

import sys

import numpy as np


def fcurves(action):
    if getattr(action, "layers", None):  # Blender >= 4.4: layered actions
        for layer in action.layers:
            for strip in layer.strips:
                for bag in strip.channelbags:
                    yield from bag.fcurves
    else:
        yield from action.fcurves


def main(path, out, fps):
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps = int(round(fps))
    scene.render.fps_base = scene.render.fps / fps
    bpy.ops.import_scene.gltf(filepath=path)
    mesh = next(o for o in bpy.data.objects if o.type == "MESH" and any(m.type == "ARMATURE" for m in o.modifiers))
    action = next(iter(bpy.data.actions))
    curves = list(fcurves(action))
    keys = np.array([len(fc.keyframe_points) for fc in curves])
    paths = np.array([fc.data_path for fc in curves])
    spans = np.array([np.ptp([kp.co[1] for kp in fc.keyframe_points]) if len(fc.keyframe_points) else 0.0
                      for fc in curves])
    first, last = (int(round(f)) for f in action.frame_range)
    n = len(mesh.data.vertices)
    rest = np.empty(n * 3)
    mesh.data.vertices.foreach_get("co", rest)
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
    np.savez(out, rest=rest.reshape(-1, 3), frames=np.array(frames), keyframes=keys, first=first, last=last,
             curve_paths=paths, curve_spans=spans)


def blender_python():
    """The interpreter that has ``bpy``: ``$NEARRIGID_BLENDER_PYTHON``, else ``.venv/blender`` (scripts/_client_tools.sh)."""
    import os
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    return Path(os.environ.get("NEARRIGID_BLENDER_PYTHON") or root / ".venv" / "blender" / "bin" / "python")


def blender_playback(path, fps: float, workdir, timeout: float = 600) -> dict:
    """Play ``path`` in Blender in a child process; ``{"rest", "frames", "keyframes", "curve_paths",
    "curve_spans"}`` arrays.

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
        proc = subprocess.run([str(python), "-m", "pipeline.qa.blender_play", str(path), out, str(float(fps))],
                              capture_output=True, text=True, timeout=timeout, cwd=root)
        if proc.returncode != 0:
            raise RuntimeError(f"Blender could not play {path}: {proc.stderr.strip()[-2000:]}")
        with np.load(out) as d:
            return {k: d[k] for k in ("rest", "frames", "keyframes", "curve_paths", "curve_spans")}
    finally:
        os.unlink(out)


def aligned_error(rest, frames, X, used=None, first: int = 0) -> float:
    """The export's ``1000 * RMS / bbox diagonal`` of Blender's frames against the input ``X (T, n, 3)``.

    Blender turns glTF's +Y up into its +Z up and may order vertices its own way: one rigid map
    (Kabsch) takes its rest mesh onto ``X[0]``, then each input vertex is paired with the nearest
    mapped rest vertex. Raises ValueError when the pairing is not one to one. ``first = 1``
    leaves the reference frame out of the sum (the convention of Dem Bones' figures).
    """
    from scipy.spatial import cKDTree

    from nearrigid.rigidity import fit_rigid_motions

    X = np.asarray(X, dtype=np.float64)
    rest = np.asarray(rest, dtype=np.float64)
    if rest.shape != X[0].shape or len(frames) != len(X):
        raise ValueError(f"Blender played {len(frames)} frames of {len(rest)} vertices, expected {X.shape[:2]}")
    R, t = fit_rigid_motions(np.stack([rest, X[0]]), np.zeros(len(rest), dtype=np.int64), 1)
    A, b = R[0, 1], t[0, 1]
    diag = float(np.linalg.norm(X[0].max(0) - X[0].min(0)))
    dist, order = cKDTree(rest @ A.T + b).query(X[0])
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
    main(sys.argv[1], sys.argv[2], float(sys.argv[3]))
