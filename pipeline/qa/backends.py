"""The two renderers of one pose (``backend=``), which draw the same flat-coloured picture.

* ``"numpy"`` (default): :func:`pipeline.qa.raster.rasterize`, a vectorised z-buffer in numpy.
* ``"open3d"``: Open3D's ``OffscreenRenderer`` (:class:`pipeline.qa.offscreen.OffscreenCanvas`);
  use it on a machine with a GPU (see that module for why it is not the default).
"""

from __future__ import annotations

import numpy as np

from nearrigid.validate import InputError, as_faces, as_frames

from .camera import Camera, frame_camera
from .offscreen import OffscreenCanvas
from .raster import check_size, flat_shade, rasterize


#: Renderers :func:`render_frame` and :func:`render_sheet` accept.
BACKENDS = ("numpy", "open3d")


def renderer(backend: str, size):
    """A function ``(V, F, colors, camera, lines) -> (H, W, 3) uint8`` for ``backend``."""
    if backend == "numpy":
        return lambda V, F, colors, camera, lines=None: rasterize(V, F, colors, camera, size, lines=lines)
    if backend == "open3d":
        return OffscreenCanvas(size).render
    raise InputError(f"backend: expected one of {BACKENDS}, got {backend!r}")


def render_frame(V, faces, face_colors, camera: Camera | None = None, size=(320, 240), lines=None, shade=True,
                 backend: str = "numpy") -> np.ndarray:
    """Render one pose with per-face colours.

    Parameters
    ----------
    V : (n, 3) float64
        Vertex positions of the pose.
    faces : (m, 3) int64
    face_colors : (m, 3) float64 in [0, 1]
    camera : Camera, optional
        Default: :func:`frame_camera` of this pose alone.
    size : (int, int)
        Width, height in pixels.
    lines : (B, 2) int64, optional
        Vertex pairs drawn as dark lines (e.g. :func:`boundary_edges`).
    shade : bool
        Scale colours by the headlight (see :func:`flat_shade`); False renders them as given.
    backend : {"numpy", "open3d"}
        :func:`rasterize` (default) or Open3D's ``OffscreenRenderer`` (:class:`OffscreenCanvas`).
        Both give the same flat colours; see the module notes for why numpy is the default.

    Returns
    -------
    image : (H, W, 3) uint8
    """
    X = as_frames(np.asarray(V)[None], name="V", min_frames=1)[0]
    F = as_faces(faces, len(X))
    colors = np.asarray(face_colors, dtype=np.float64)
    if colors.shape != (len(F), 3):
        raise InputError(f"face_colors: expected shape ({len(F)}, 3), got {colors.shape}")
    w, h = check_size(size)
    if camera is None:
        camera = frame_camera(X[None], aspect=w / h)
    if shade:
        colors = flat_shade(X, F, colors, camera.forward)
    return renderer(backend, (w, h))(X, F, colors, camera, lines=lines)
