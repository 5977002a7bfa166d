"""Open3D ``OffscreenRenderer`` images: the same flat-coloured picture as :func:`pipeline.qa.raster.rasterize`.

Unlit, post-processing off, vertices duplicated per face. It works headless here on software
Vulkan (mesa lavapipe, no display, no ``EGL_PLATFORM`` needed), but its latency on a 2-core
machine was erratic: 0.3 s to over 100 s per image depending on the load (a fresh Filament engine
per renderer, shader compilation and busy threads competing with llvmpipe's). Use it on a machine
with a GPU.
"""

from __future__ import annotations

import numpy as np

from .camera import Camera
from .raster import BACKGROUND, LINE_COLOR, check_size


class OffscreenCanvas:
    """Open3D ``OffscreenRenderer`` images of a fixed size.

    Every image gets a new renderer: on software Vulkan (mesa lavapipe), replacing the geometry
    of a live renderer made the next image take 15-70 s of CPU, erratically. A fresh renderer
    (which brings its own Filament engine) took 0.3-1 s per horse tile when the machine was
    quiet, but anywhere from 1 s to over 100 s under load, which is why ``"numpy"`` is the
    default backend.
    """

    def __init__(self, size=(320, 240)):
        import open3d as o3d

        self.width, self.height = check_size(size)
        self._o3d = o3d
        self._rendering = o3d.visualization.rendering
        self._mesh_material = self._rendering.MaterialRecord()
        self._mesh_material.shader = "defaultUnlit"
        self._line_material = self._rendering.MaterialRecord()
        self._line_material.shader = "unlitLine"
        self._line_material.line_width = 1.5

    def _new_renderer(self):
        renderer = self._rendering.OffscreenRenderer(self.width, self.height)
        scene = renderer.scene
        scene.set_background([*BACKGROUND, 1.0])
        # Unlit, flat colours need none of Filament's lighting machinery, and on software Vulkan
        # its shadow maps and image-based light alone made the first image take 10-70 s of CPU
        # (0.2 s without them, 0.02 s per image after that).
        view = scene.view
        view.set_post_processing(False)
        view.set_shadowing(False, self._rendering.View.ShadowType.PCF)
        view.set_antialiasing(False)
        view.set_ambient_occlusion(False)
        view.set_sample_count(1)
        scene.set_lighting(self._rendering.Open3DScene.LightingProfile.NO_SHADOWS, [0.0, 0.0, -1.0])
        scene.scene.enable_sun_light(False)
        scene.scene.enable_indirect_light(False)
        scene.show_skybox(False)
        return renderer

    def render(self, V, faces, face_colors, camera: Camera, lines=None) -> np.ndarray:
        """Render one image ``(H, W, 3) uint8``; ``face_colors (m, 3)`` are used as given."""
        o3d = self._o3d
        V = np.asarray(V, dtype=np.float64)
        corners = V[faces].reshape(-1, 3)
        mesh = o3d.geometry.TriangleMesh()
        mesh.vertices = o3d.utility.Vector3dVector(corners)
        mesh.triangles = o3d.utility.Vector3iVector(np.arange(len(corners), dtype=np.int32).reshape(-1, 3))
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.repeat(np.clip(face_colors, 0, 1), 3, axis=0))
        renderer = self._new_renderer()
        scene = renderer.scene
        scene.add_geometry("mesh", mesh, self._mesh_material)
        if lines is not None and len(lines):
            ls = o3d.geometry.LineSet()
            # Lift the lines a little towards the camera so the surface does not hide them.
            ls.points = o3d.utility.Vector3dVector(V + camera.forward * 2e-3 * camera.half_height)
            ls.lines = o3d.utility.Vector2iVector(np.asarray(lines, dtype=np.int32))
            ls.paint_uniform_color(LINE_COLOR)
            scene.add_geometry("lines", ls, self._line_material)
        cam = scene.camera
        cam.set_projection(
            self._rendering.Camera.Projection.Ortho,
            -camera.half_width, camera.half_width, -camera.half_height, camera.half_height,
            1e-3 * camera.depth, 3.0 * camera.depth,
        )
        cam.look_at(camera.center, camera.eye, camera.up)
        img = np.ascontiguousarray(np.asarray(renderer.render_to_image())[..., :3], dtype=np.uint8)
        del scene, renderer
        return img
