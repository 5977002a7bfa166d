"""Run by tests in a separate process: Blender (``bpy``) imports a .glb and plays its action.

``python tests/blender_play.py FILE.glb OUT.npz FPS`` writes ``rest (n, 3)`` (the imported mesh's
vertices), ``frames (T, n, 3)`` (the evaluated, skinned mesh in world coordinates at every frame
of the action) and ``keyframes (c,)`` (keyframe points of every animation curve). Blender is
imported here only: a crash in it cannot take the test process down.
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
    keys = np.array([len(fc.keyframe_points) for fc in fcurves(action)])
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
    np.savez(out, rest=rest.reshape(-1, 3), frames=np.array(frames), keyframes=keys, first=first, last=last)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], float(sys.argv[3]))
