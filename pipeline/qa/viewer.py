"""An Open3D window to look at a segmented animation: parts, heat map, boundaries, feature faces.

:class:`AnimationViewer` holds the state (frame, toggles, which mesh) and one method per key;
the key callbacks only call those methods, so a test or a script drives the viewer exactly as a
person would, without a keyboard: ``viewer.step(1); img = viewer.capture()``.

Colours are the ones :mod:`pipeline.qa.render` puts on the sheets (:func:`part_colors`,
:func:`heat_colors`), so a part in the window is the same colour as in ``sheet.png``.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

from nearrigid.validate import InputError
from nearrigid.unit_frame import unit_frame

from .camera import frame_camera, view_axes
from .meshview import MeshView
from .raster import BACKGROUND, flat_shade

log = logging.getLogger(__name__)

from .viewer_keys import KEY_HELP, KEYS  # noqa: E402  (re-exported)

_FEATURE_COLOR = np.array([0.05, 0.05, 0.05])
_LINE_COLOR = (0.05, 0.05, 0.05)
#: The near plane, as a fraction of the scene's diagonal; the text sits at twice that depth.
_NEAR = 0.002

__all__ = ["AnimationViewer", "KEYS", "KEY_HELP", "MeshView", "NoDisplayError", "view"]


class NoDisplayError(RuntimeError):
    """There is no display to open a window on (one line for the user; the CLI prints it)."""


class AnimationViewer:
    """State and actions of the viewer window (see :data:`KEYS`).

    Parameters
    ----------
    frames : (T, n, 3) float64
    faces : (m, 3) int64
    labels : (m,) int64
    face_heat : (m,) float64, optional
        Per-face deformation; computed from ``frames`` when the heat map is first shown.
    feature_faces : (k,) int64 or (m,) bool, optional
    coarse : MeshView or tuple, optional
        ``(frames_c, faces_c, labels_c[, face_heat_c[, feature_faces_c]])`` of the coarse mesh.
    fps : float
        Playback speed.
    size : (int, int)
        Window width, height.
    title : str
    view_dir, up : optional
        The camera: a name of :data:`pipeline.qa.camera.VIEWS` or a direction, and up
        (default: :func:`pipeline.qa.camera.view_axes`, the figure's front or side).

    Notes
    -----
    Nothing opens until :meth:`open`. The frame index is shared by both meshes (taken modulo
    each one's frame count) and numbered from 0, as on the sheets. The coarse mesh's parts keep
    the original's colours (same part numbers, same colours).
    """

    def __init__(self, frames, faces, labels, face_heat=None, feature_faces=None, coarse=None,
                 fps: float = 12.0, size=(1024, 768), title: str = "nearrigid", view_dir=None, up=None):
        self.meshes = [MeshView(frames, faces, labels, face_heat, feature_faces, name="original")]
        if coarse is not None:
            self.meshes.append(MeshView.coerce(coarse, colors=self.meshes[0].colors))
        if not fps > 0:
            raise InputError(f"fps: expected a positive frame rate, got {fps}")
        self.fps = float(fps)
        self.size = (int(size[0]), int(size[1]))
        self.title = title
        self.frame = 0
        self.active = 0
        self.playing = False
        self.show_boundaries = False
        self.show_heat = False
        self.show_features = False
        self.show_help = False
        self.vis = None
        #: GLFW key code -> the callback registered for it (what a key press calls), once open.
        self.key_callbacks: dict = {}
        self._last_tick = 0.0
        # Drawn in the unit frame of the original reference pose: Open3D holds float32, which
        # cannot hold coordinates of 1e40 or 1e-40 units. vertices() stays in the input's units.
        self.unit = unit_frame(self.meshes[0].frames[0])
        unit_frames = [self.unit.to_unit(mv.frames) for mv in self.meshes]
        all_points = np.concatenate([U.reshape(-1, 3) for U in unit_frames])
        # Oriented on the original animation's reference pose (see camera.view_axes); framed on
        # every point, since the window's camera stays put while the animation plays.
        if up is None or view_dir is None or isinstance(view_dir, str):
            auto_up, auto_dir = view_axes(unit_frames[0], "auto" if view_dir is None else view_dir)
            up = auto_up if up is None else up
            view_dir = auto_dir if view_dir is None or isinstance(view_dir, str) else view_dir
        self.camera = frame_camera(all_points[None], aspect=self.size[0] / self.size[1], view_dir=view_dir, up=up)
        self._lo, self._hi = all_points.min(axis=0), all_points.max(axis=0)
        self._marker_radius = 0.012 * float(np.linalg.norm(self._hi - self._lo))

    # ------------------------------------------------------------------ pure state (no window)

    @property
    def mesh(self) -> MeshView:
        return self.meshes[self.active]

    @property
    def n_frames(self) -> int:
        return max(len(mv.frames) for mv in self.meshes)

    def vertices(self) -> np.ndarray:
        """Current pose of the active mesh, ``(n, 3)``."""
        mv = self.mesh
        return mv.frames[self.frame % len(mv.frames)]

    def face_colors(self) -> np.ndarray:
        """Current per-face colours ``(m, 3)``: parts or heat, feature faces on top if shown."""
        mv = self.mesh
        rgb = (mv.heat_rgb if self.show_heat else mv.part_rgb).copy()
        if self.show_features and len(mv.feature_faces):
            rgb[mv.feature_faces] = _FEATURE_COLOR
        return rgb

    def status(self) -> str:
        """The on-screen line: frame (from 0, as on the sheet), mesh and mode."""
        mv = self.mesh
        return (f"frame {self.frame}/{self.n_frames}  {mv.name} ({len(mv.faces)} faces)  "
                f"{'heat' if self.show_heat else 'parts'}{' +boundaries' if self.show_boundaries else ''}"
                f"{' +features' if self.show_features else ''}{' playing' if self.playing else ''}")

    # ------------------------------------------------------------------ actions (the keys)

    def step(self, k: int = 1) -> None:
        """Move ``k`` frames (negative: back), wrapping around."""
        self.frame = (self.frame + int(k)) % self.n_frames
        self._refresh(geometry_only=True)

    def step_forward(self) -> None:
        self.step(1)

    def step_back(self) -> None:
        self.step(-1)

    def toggle_play(self) -> None:
        self.playing = not self.playing
        self._last_tick = time.monotonic()
        log.info("%s", self.status())

    def toggle_boundaries(self) -> None:
        self.show_boundaries = not self.show_boundaries
        self._refresh()

    def toggle_heat(self) -> None:
        self.show_heat = not self.show_heat
        self._refresh()

    def toggle_features(self) -> None:
        if not any(len(mv.feature_faces) for mv in self.meshes):
            log.warning("no feature faces to show")
        self.show_features = not self.show_features
        self._refresh()

    def toggle_coarse(self) -> None:
        if len(self.meshes) < 2:
            log.warning("no coarse mesh to switch to")
            return
        self.active = 1 - self.active
        self._refresh()

    def toggle_help(self) -> None:
        self.show_help = not self.show_help
        self._place_overlay()
        self.render()

    def save_screenshot(self, path=None) -> Path:
        """Write the window as PNG: ``path``, else the first free ``nearrigid-frame-NNNN[-k].png`` here."""
        from .image_io import write_png

        if path is None:
            stem = f"nearrigid-frame-{self.frame:04d}"
            path = next(Path(f"{stem}{f'-{k}' if k else ''}.png") for k in range(10000)
                        if not Path(f"{stem}{f'-{k}' if k else ''}.png").exists())
        img = np.round(np.clip(self.capture(), 0, 1) * 255).astype(np.uint8)
        write_png(path, img)
        log.warning("saved %s", path)
        return Path(path)

    def close(self) -> None:
        """Close the window (safe to call twice)."""
        vis, self.vis = self.vis, None
        if vis is not None:
            vis.close()
            vis.destroy_window()

    # ------------------------------------------------------------------ window

    def open(self, visible: bool = True, announce: bool = True) -> "AnimationViewer":
        """Create the window, show frame 0, register the keys; print them if ``announce``.

        ``visible=False`` renders offscreen (Open3D falls back to EGL without a display), for
        scripts that only :meth:`capture`.

        Raises
        ------
        NoDisplayError
            ``visible`` on Linux without ``DISPLAY`` / ``WAYLAND_DISPLAY``: Open3D would silently
            fall back to an invisible offscreen context and :meth:`run` would wait forever.
        """
        if visible and sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise NoDisplayError(
                "no display to open the viewer on (DISPLAY is not set): run it on a desktop, over "
                "ssh -X, or under xvfb-run; `nearrigid render` makes a headless contact sheet"
            )
        import open3d as o3d

        self._o3d = o3d
        vis = o3d.visualization.VisualizerWithKeyCallback()
        if not vis.create_window(window_name=self.title, width=self.size[0], height=self.size[1], visible=visible):
            raise RuntimeError("could not open an Open3D window (no display? set DISPLAY or run under Xvfb)")
        self.vis = vis
        opt = vis.get_render_option()
        opt.background_color = np.array(BACKGROUND)
        opt.mesh_show_back_face = True
        # Shaded here like the sheets (a headlight from the current view, refreshed on every
        # step or toggle): Open3D's own lights wash face colours out to white.
        opt.light_on = False
        opt.line_width = 2.0
        # A line set spanning every pose of every mesh makes Open3D's view fit the whole motion
        # (its zoom is relative to the bounding box); its one zero-length white line shows nothing.
        frame_box = o3d.geometry.LineSet()
        frame_box.points = o3d.utility.Vector3dVector(np.stack([self._lo, self._hi]))
        frame_box.lines = o3d.utility.Vector2iVector(np.zeros((1, 2), dtype=np.int32))
        frame_box.paint_uniform_color([1.0, 1.0, 1.0])
        vis.add_geometry(frame_box)
        self._tri = o3d.geometry.TriangleMesh()
        self._lines = o3d.geometry.LineSet()
        self._markers = o3d.geometry.TriangleMesh()
        self._overlay = o3d.geometry.TriangleMesh()
        self._overlay_pose = None
        self._shown = {"mesh": False, "lines": False, "markers": False, "overlay": False}
        self._sphere = o3d.geometry.TriangleMesh.create_sphere(radius=self._marker_radius, resolution=6)
        self._refresh()
        ctr = vis.get_view_control()
        ctr.set_lookat(self.camera.center)
        ctr.set_front(self.camera.forward)
        ctr.set_up(self.camera.up)
        ctr.set_zoom(0.5)
        # The on-screen text sits just beyond a near plane fixed close to the camera.
        ctr.set_constant_z_near(_NEAR * float(np.linalg.norm(self._hi - self._lo)))
        self._place_overlay()
        self.key_callbacks = {}
        for codes, _, method, _ in KEYS:
            action = getattr(self, method)
            for code in codes:
                self.key_callbacks[code] = self._key(action)
                vis.register_key_callback(code, self.key_callbacks[code])
        vis.register_animation_callback(self._tick)
        if announce:
            sys.stderr.write(f"nearrigid viewer: {self.status()}\n{KEY_HELP}")
            sys.stderr.flush()
        self.render()
        return self

    def run(self) -> None:
        """Open the window if needed and block until the user closes it."""
        if self.vis is None:
            self.open()
        try:
            self.vis.run()
        finally:
            self.close()

    def render(self) -> None:
        """Process window events and redraw once (what the event loop does each tick)."""
        if self.vis is not None:
            self.vis.poll_events()
            self.vis.update_renderer()

    def capture(self) -> np.ndarray:
        """The window's current image, ``(H, W, 3) float32`` in [0, 1]."""
        if self.vis is None:
            raise RuntimeError("capture: the viewer window is not open (call open() first)")
        return np.asarray(self.vis.capture_screen_float_buffer(do_render=True), dtype=np.float32).copy()

    def _key(self, action):
        def callback(vis):
            action()
            return self.vis is not None
        return callback

    def _tick(self, vis) -> bool:
        pose = np.asarray(self.vis.get_view_control().convert_to_pinhole_camera_parameters().extrinsic)
        moved = self._overlay_pose is not None and not np.allclose(pose, self._overlay_pose)
        if moved:  # the user turned the view: the text follows
            self._place_overlay()
        if not self.playing:
            return moved
        now = time.monotonic()
        if now - self._last_tick < 1.0 / self.fps:
            return False
        self._last_tick = now
        self.step(1)
        return True

    def _refresh(self, geometry_only: bool = False) -> None:
        """Push the current state to the Open3D geometries (no-op while the window is closed)."""
        if self.vis is None:
            return
        o3d = self._o3d
        mv = self.mesh
        V = self.unit.to_unit(self.vertices())
        corners = V[mv.faces].reshape(-1, 3)
        tri = self._tri
        # Duplicated vertices per face: flat colours that never blend across faces.
        tri.vertices = o3d.utility.Vector3dVector(corners)
        if len(tri.triangles) != len(mv.faces):
            tri.triangles = o3d.utility.Vector3iVector(np.arange(len(corners), dtype=np.int32).reshape(-1, 3))
        shaded = flat_shade(V, mv.faces, self.face_colors(), self._view_direction())
        tri.vertex_colors = o3d.utility.Vector3dVector(np.repeat(shaded, 3, axis=0))
        self._show("mesh", tri, True)

        lines = self._lines
        if self.show_boundaries and len(mv.boundary):
            # Nudged towards the camera so the surface does not swallow them (same depth).
            lines.points = o3d.utility.Vector3dVector(V + self._view_direction() * 0.4 * self._marker_radius)
            if not geometry_only:
                lines.lines = o3d.utility.Vector2iVector(mv.boundary.astype(np.int32))
                lines.paint_uniform_color(_LINE_COLOR)
            self._show("lines", lines, True)
        else:
            self._show("lines", lines, False)

        markers = self._markers
        if self.show_features and len(mv.feature_faces):
            # A small sphere on every feature face: a single face is too small to see otherwise.
            sv = np.asarray(self._sphere.vertices)
            st = np.asarray(self._sphere.triangles)
            centres = V[mv.faces[mv.feature_faces]].mean(axis=1)
            k = len(centres)
            markers.vertices = o3d.utility.Vector3dVector((centres[:, None, :] + sv[None]).reshape(-1, 3))
            if not geometry_only or len(markers.triangles) != k * len(st):
                markers.triangles = o3d.utility.Vector3iVector((st[None] + len(sv) * np.arange(k)[:, None, None]).reshape(-1, 3))
                markers.paint_uniform_color([0.95, 0.05, 0.05])
            markers.compute_vertex_normals()
            self._show("markers", markers, True)
        else:
            self._show("markers", markers, False)
        self._place_overlay()
        self.render()

    def _place_overlay(self) -> None:
        """Put the status line (and the key list if shown) in front of the current camera."""
        if self.vis is None or not self._shown["mesh"]:
            return
        from .overlay import overlay_geometry

        o3d = self._o3d
        params = self.vis.get_view_control().convert_to_pinhole_camera_parameters()
        self._overlay_pose = np.asarray(params.extrinsic).copy()
        keys = ["keys:"] + [f"  {names}\t{what}" for _, names, _, what in KEYS]
        lines = [self.status() + "    ? keys"] + (keys if self.show_help else [])
        depth = 2.0 * _NEAR * float(np.linalg.norm(self._hi - self._lo))
        V, T, C = overlay_geometry(lines, params.intrinsic.intrinsic_matrix, params.extrinsic, depth)
        ov = self._overlay
        ov.vertices, ov.triangles = o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(T)
        ov.vertex_colors = o3d.utility.Vector3dVector(C)
        self._show("overlay", ov, True)

    def _view_direction(self) -> np.ndarray:
        """Direction from the scene towards the camera as the window shows it now."""
        if not self._shown["mesh"]:
            return self.camera.forward
        extrinsic = self.vis.get_view_control().convert_to_pinhole_camera_parameters().extrinsic
        # Camera looks along +z of its frame; the world direction towards it is -R^T e_z.
        return -np.asarray(extrinsic)[2, :3]

    def _show(self, key: str, geometry, on: bool) -> None:
        if on and not self._shown[key]:
            self.vis.add_geometry(geometry, reset_bounding_box=False)
        elif on:
            self.vis.update_geometry(geometry)
        elif self._shown[key]:
            self.vis.remove_geometry(geometry, reset_bounding_box=False)
        self._shown[key] = on


def view(frames, faces, labels, face_heat=None, feature_faces=None, coarse=None, fps: float = 12.0,
         size=(1024, 768), title: str = "nearrigid", view_dir=None, up=None, screenshot=None, frame: int = 0) -> None:
    """Open the viewer window on an animation and block until it is closed.

    Parameters are those of :class:`AnimationViewer`; the keys are :data:`KEYS` (printed to
    stderr when the window opens, :data:`KEY_HELP` for a ``--help`` text). With ``screenshot``
    (a ``.png`` path) the window shows ``frame`` (from 0, as on the sheet), is written there and
    closes.
    """
    v = AnimationViewer(frames, faces, labels, face_heat=face_heat, feature_faces=feature_faces, coarse=coarse,
                        fps=fps, size=size, title=title, view_dir=view_dir, up=up)
    if screenshot is None:
        v.run()
        return
    from .image_io import check_png_path

    check_png_path(screenshot)
    if not 0 <= int(frame) < v.n_frames:
        raise InputError(f"--frame: expected 0..{v.n_frames - 1}, got {frame}")
    v.frame = int(frame)
    try:
        v.open(announce=False)
        v.render()
        v.save_screenshot(screenshot)
    finally:
        v.close()
