"""A rig as FBX, written by Blender's own exporter (``bpy``, Blender as a Python module).

There is no free FBX SDK for Python, so the rig goes through Blender: our glTF of the rig
(:func:`pipeline.io.gltf.glb_bytes`) is imported by Blender's glTF importer and exported with
``bpy.ops.export_scene.fbx`` (armature and mesh, the animation baked with one key per frame and
no simplification, no leaf bones, FBX's +Y up, -Z forward: Blender's importers read it back as
they read the .glb). bpy pins numpy < 2, so it runs in a child process of its own interpreter,
:func:`blender_python`: ``python -m pipeline.io.fbx FILE.glb OUT.fbx FPS``.
"""

import os
import sys
from pathlib import Path

#: What the one-line error says when there is no Blender.
INSTALL = ("set NEARRIGID_BLENDER_PYTHON to a Python that has bpy (Blender as a module: pip install "
           "'nearrigid[blender]' into a venv of its own, as scripts/_client_tools.sh does in .venv/blender)")


def blender_python() -> Path:
    """The interpreter that has ``bpy``: ``$NEARRIGID_BLENDER_PYTHON``, else ``.venv/blender`` of the checkout."""
    root = Path(__file__).resolve().parents[2]
    return Path(os.environ.get("NEARRIGID_BLENDER_PYTHON") or root / ".venv" / "blender" / "bin" / "python")


def require_blender(path) -> Path:
    """:func:`blender_python`, or InputError(path) saying how to get one."""
    from ..errors import InputError

    python = blender_python()
    if not python.is_file():
        raise InputError(path, f"writing .fbx needs Blender, none at {python}: {INSTALL}")
    return python


def run_blender(module: str, args, timeout: float = 900):
    """Run ``python -m module *args`` in Blender's interpreter (cwd: this checkout); RuntimeError if it fails."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONPATH=str(root))
    proc = subprocess.run([str(blender_python()), "-m", module, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=root, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"Blender failed ({module} {' '.join(map(str, args))}): {proc.stderr.strip()[-2000:]}")
    return proc


def write_fbx(path, rest, faces, rig, fps: float, generator: str = "nearrigid") -> Path:
    """Write the rig as FBX through Blender, atomically. Returns the path.

    Parameters are those of :func:`pipeline.io.gltf.glb_bytes`.
    """
    from .atomic import atomic_path
    from dataclasses import replace

    from .gltf import glb_bytes

    path = Path(path)
    require_blender(path)
    with atomic_path(path) as tmp:
        glb = tmp.with_name(tmp.stem + ".glb")
        # One FBX take over every frame: the clips of a several-clip rig are not separate takes here.
        glb.write_bytes(glb_bytes(rest, faces, replace(rig, clips=()), fps, generator=generator))
        run_blender("pipeline.io.fbx", [glb, tmp, float(fps)])
        glb.unlink()
    return path


def set_fps(scene, fps: float) -> None:
    """Blender's integer ``fps`` and ``fps_base`` for any rate."""
    scene.render.fps = max(1, int(round(fps)))
    scene.render.fps_base = scene.render.fps / fps


def main(glb: str, out: str, fps: float) -> None:  # runs inside Blender's interpreter
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    set_fps(scene, fps)
    bpy.ops.import_scene.gltf(filepath=glb)
    first, last = (int(round(f)) for f in next(iter(bpy.data.actions)).frame_range)
    scene.frame_start, scene.frame_end = first, last
    bpy.ops.export_scene.fbx(
        filepath=out, use_selection=False, object_types={"ARMATURE", "MESH"}, apply_unit_scale=True,
        apply_scale_options="FBX_SCALE_NONE", axis_forward="-Z", axis_up="Y", use_mesh_modifiers=False,
        mesh_smooth_type="FACE", add_leaf_bones=False, primary_bone_axis="Y", secondary_bone_axis="X",
        use_armature_deform_only=False, armature_nodetype="NULL", bake_anim=True, bake_anim_use_all_bones=True,
        bake_anim_use_nla_strips=False, bake_anim_use_all_actions=False, bake_anim_force_startend_keying=True,
        bake_anim_step=1.0, bake_anim_simplify_factor=0.0, path_mode="AUTO")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], float(sys.argv[3]))
