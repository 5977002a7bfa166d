"""Blender (``bpy``) writes an animation as .abc and .usdc with its own exporters, for the cache-reading tests and ``scripts/bench --formats abc,usdc``.

``python scripts/benchlib/blender_caches.py FRAMES.npz OUTDIR`` (run by Blender's Python, ``.venv/blender``)
builds one mesh from ``frames[0]`` and ``faces`` (``Mesh.from_pydata``, so vertex order is the
input's), gives it one shape key per frame keyed on at its frame only (scene frame ``1 + t`` shows
``frames[t]``), and writes ``OUTDIR/anim.abc`` (``wm.alembic_export``) and
``OUTDIR/anim.usdc`` (``wm.usd_export``, animation on, shape keys off) of scene frames
``1..T``. Blender's Alembic exporter writes its Z-up points in Alembic's Y up (``x, y, z ->
x, z, -y``, in the points themselves; the transform stays the identity); the USD exporter keeps
Z up and says so in the stage's ``upAxis``.
Imports nothing of ours: bpy pins numpy < 2.
"""

import sys
from pathlib import Path

import numpy as np


def main(npz, outdir):
    import bpy

    outdir = Path(outdir)
    with np.load(npz) as d:
        frames, faces = d["frames"], d["faces"]
    T = len(frames)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps = 24
    scene.frame_start, scene.frame_end = 1, T
    mesh = bpy.data.meshes.new("horse")
    mesh.from_pydata([tuple(map(float, v)) for v in frames[0]], [], [tuple(map(int, f)) for f in faces])
    mesh.update()
    obj = bpy.data.objects.new("horse", mesh)
    scene.collection.objects.link(obj)
    # One shape key per frame, its value 1 at its own frame and 0 elsewhere (constant keys):
    # the evaluated mesh at scene frame 1 + t is frames[t], to float32.
    obj.shape_key_add(name="basis", from_mix=False)
    for t in range(1, T):
        key = obj.shape_key_add(name=f"f{t:04d}", from_mix=False)
        key.data.foreach_set("co", np.ascontiguousarray(frames[t], dtype=np.float32).ravel())
        for frame, value in ((t, 0.0), (t + 1, 1.0), (t + 2, 0.0)):
            key.value = value
            key.keyframe_insert("value", frame=frame)
    for fc in mesh.shape_keys.animation_data.action.layers[0].strips[0].channelbags[0].fcurves:
        for point in fc.keyframe_points:
            point.interpolation = "CONSTANT"
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    bpy.ops.wm.alembic_export(filepath=str(outdir / "anim.abc"), selected=True,
                              uvs=False, normals=False, orcos=False, evaluation_mode="RENDER",
                              export_custom_properties=False)
    bpy.ops.wm.usd_export(filepath=str(outdir / "anim.usdc"), selected_objects_only=True,
                          export_animation=True, export_shapekeys=False, export_materials=False,
                          export_uvmaps=False, export_normals=False, evaluation_mode="RENDER")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
