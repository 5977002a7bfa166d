"""Flat-shaded orthographic images of one pose: a numpy z-buffer and the renderer switch.

Faces are flat-coloured and the shading (a two-sided headlight, :func:`flat_shade`) only scales a
face's colour, so every pixel is exactly a shaded face colour or the background, which is what
the tests count.

:func:`rasterize` is a vectorised z-buffer in numpy: about 20-60 ms per 320 x 240 tile of the
16.8k-face horse, deterministic, no graphics stack at all. :mod:`pipeline.qa.backends` chooses
between it and Open3D's ``OffscreenRenderer`` (:mod:`pipeline.qa.offscreen`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nearrigid.validate import InputError, as_faces, as_frames

from .camera import Camera

#: Sheet background (RGB in [0, 1]). Shaded faces never reach it (see ``_SHADE``).
BACKGROUND = (1.0, 1.0, 1.0)
#: Face brightness is ``_SHADE[0] + _SHADE[1] * |n . view|``: at most 0.92, so even a white heat
#: face stays visible on the white background; at least 0.5, so colours stay recognisable.
_SHADE = (0.5, 0.42)
#: Colour of part-boundary lines.
LINE_COLOR = (0.08, 0.08, 0.08)

def flat_shade(V, faces, colors, view_dir) -> np.ndarray:
    """Face colours ``(m, 3)`` scaled by a two-sided headlight from ``view_dir``.

    Degenerate faces (no normal) keep the brightest shade.
    """
    tri = np.asarray(V, dtype=np.float64)[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1)
    d = np.asarray(view_dir, dtype=np.float64)
    d = d / np.linalg.norm(d)
    cos = np.divide(np.abs(n @ d), length, out=np.ones(len(n)), where=length > 0)
    return np.asarray(colors, dtype=np.float64) * (_SHADE[0] + _SHADE[1] * cos)[:, None]



def check_size(size) -> tuple[int, int]:
    try:
        w, h = (int(s) for s in size)
    except (TypeError, ValueError):
        raise InputError(f"size: expected (width, height) in pixels, got {size!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise InputError(f"size: expected width and height in [16, 8192] pixels, got {w} x {h}")
    return w, h



# ----------------------------------------------------------------------------- numpy z-buffer

#: Rasterise at most this many candidate (triangle, pixel) pairs at once (memory ~ 100 B each).
_RASTER_CHUNK = 2_000_000


def project(V, camera: Camera, w: int, h: int):
    """Pixel coordinates ``(n, 2)`` (x right, y down, pixel centres at +0.5) and depth towards the camera."""
    right = np.cross(camera.up, camera.forward)
    P = np.asarray(V, dtype=np.float64) - camera.center
    x = (P @ right / camera.half_width * 0.5 + 0.5) * w
    y = (0.5 - P @ camera.up / camera.half_height * 0.5) * h
    return np.stack([x, y], axis=1), P @ camera.forward


@dataclass(frozen=True, eq=False)
class FaceBuffer:
    """Which face every pixel shows: ``owner (H, W)`` int64 (-1: background), its depth, the projection."""

    owner: np.ndarray
    depth: np.ndarray
    xy: np.ndarray
    z: np.ndarray
    camera: Camera

    def paint(self, face_colors, lines=None, background=BACKGROUND) -> np.ndarray:
        """``(H, W, 3) uint8``: every pixel its face's colour (used as given) or ``background``."""
        h, w = self.owner.shape
        owner = self.owner.reshape(-1)
        img = np.empty((w * h, 3), dtype=np.uint8)
        img[:] = np.round(np.asarray(background, dtype=np.float64) * 255).astype(np.uint8)
        hit = owner >= 0
        rgb = np.round(np.clip(np.asarray(face_colors, dtype=np.float64), 0, 1) * 255).astype(np.uint8)
        img[hit] = rgb[owner[hit]]
        if lines is not None and len(lines):
            _draw_lines(img, self.depth.reshape(-1), self.xy, self.z, np.asarray(lines, dtype=np.int64), w, h,
                        self.camera)
        return img.reshape(h, w, 3)


def face_buffer(V, faces, camera: Camera, size=(320, 240)) -> FaceBuffer:
    """The nearest face at every pixel centre of an orthographic view (numpy z-buffer).

    Parameters
    ----------
    V : (n, 3) float64
    faces : (m, 3) int64
    camera : Camera
    size : (int, int)
        Width, height.

    Returns
    -------
    FaceBuffer
        ``owner (H, W)`` int64, -1 where no face is.

    Notes
    -----
    A pixel belongs to a triangle when its centre is inside (edge functions of one sign, both
    orientations, so back faces show); the nearest triangle wins. Everything is vectorised over
    (triangle, pixel-in-bounding-box) pairs, in chunks of ``_RASTER_CHUNK``.
    """
    w, h = check_size(size)
    F = np.asarray(faces, dtype=np.int64)
    xy, z = project(V, camera, w, h)
    tri = xy[F]  # (m, 3, 2)
    lo = np.maximum(np.ceil(tri.min(axis=1) - 0.5).astype(np.int64), 0)
    hi = np.minimum(np.floor(tri.max(axis=1) - 0.5).astype(np.int64), [w - 1, h - 1])
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    keep = np.flatnonzero(np.all(hi >= lo, axis=1) & (np.abs(area) > 1e-12))
    bw = hi[keep, 0] - lo[keep, 0] + 1
    count = bw * (hi[keep, 1] - lo[keep, 1] + 1)
    depth = np.full(w * h, -np.inf)
    owner = np.full(w * h, -1, dtype=np.int64)
    # Chunks of whole triangles whose candidate pixels fit the budget.
    start = 0
    csum = np.concatenate([[0], np.cumsum(count)])
    while start < len(keep):
        stop = max(start + 1, int(np.searchsorted(csum, csum[start] + _RASTER_CHUNK, side="right")) - 1)
        stop = min(stop, len(keep))
        sel, cnt = keep[start:stop], count[start:stop]
        t = np.repeat(np.arange(len(sel)), cnt)
        off = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        px = lo[sel[t], 0] + off % bw[start:stop][t]
        py = lo[sel[t], 1] + off // bw[start:stop][t]
        f = sel[t]
        cx, cy = px + 0.5, py + 0.5
        a = tri[f, 0]
        # Barycentric weights of the pixel centre (signed areas / triangle area).
        wb = ((cx - a[:, 0]) * e2[f, 1] - (cy - a[:, 1]) * e2[f, 0]) / area[f]
        wc = ((cy - a[:, 1]) * e1[f, 0] - (cx - a[:, 0]) * e1[f, 1]) / area[f]
        wa = 1.0 - wb - wc
        inside = (wa >= 0) & (wb >= 0) & (wc >= 0)
        zf = z[F[f, 0]] * wa + z[F[f, 1]] * wb + z[F[f, 2]] * wc
        _keep_nearest((py * w + px)[inside], zf[inside], f[inside], depth, owner)
        start = stop
    return FaceBuffer(owner.reshape(h, w), depth.reshape(h, w), xy, z, camera)


def _keep_nearest(pix, zf, f, depth, owner) -> None:
    """Write the nearest fragment per pixel into ``depth`` / ``owner`` (in place) where it is closer."""
    # Sort by pixel, then by decreasing depth towards the camera.
    order = np.lexsort((-zf, pix))
    pix, zf, f = pix[order], zf[order], f[order]
    first = np.flatnonzero(np.concatenate([[True], pix[1:] != pix[:-1]]))
    pix, zf, f = pix[first], zf[first], f[first]
    closer = zf > depth[pix]
    depth[pix[closer]] = zf[closer]
    owner[pix[closer]] = f[closer]


def rasterize(V, faces, face_colors, camera: Camera, size=(320, 240), lines=None, background=BACKGROUND) -> np.ndarray:
    """Flat-coloured orthographic z-buffer rendering in numpy, ``(H, W, 3) uint8``.

    Parameters
    ----------
    V : (n, 3) float64
    faces : (m, 3) int64
    face_colors : (m, 3) float64 in [0, 1]
        Used as given (shade them first with :func:`flat_shade`).
    camera : Camera
    size : (int, int)
        Width, height.
    lines : (B, 2) int64, optional
        Vertex pairs drawn as 1-pixel dark lines where not hidden by the surface.
    background : (3,) float

    Notes
    -----
    :func:`face_buffer`, then :meth:`FaceBuffer.paint`. No anti-aliasing: every pixel is exactly
    a face colour, a line or the background.
    """
    return face_buffer(V, faces, camera, size).paint(face_colors, lines=lines, background=background)


def _draw_lines(img, depth, xy, z, lines, w, h, camera: Camera) -> None:
    """Dark 1-pixel segments, sampled every half pixel, hidden where the surface is in front."""
    p0, p1 = xy[lines[:, 0]], xy[lines[:, 1]]
    n = np.maximum(np.ceil(2 * np.linalg.norm(p1 - p0, axis=1)).astype(np.int64), 1) + 1
    seg = np.repeat(np.arange(len(lines)), n)
    s = (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n - 1, n).clip(min=1)
    pts = p0[seg] + (p1[seg] - p0[seg]) * s[:, None]
    zs = z[lines[seg, 0]] + (z[lines[seg, 1]] - z[lines[seg, 0]]) * s
    # Visible if not behind the surface by more than a sliver of the view depth.
    tol = 2e-3 * camera.depth
    color = np.round(np.asarray(LINE_COLOR) * 255).astype(np.uint8)
    px = np.floor(pts[:, 0]).astype(np.int64)
    py = np.floor(pts[:, 1]).astype(np.int64)
    ok = (px >= 0) & (px < w) & (py >= 0) & (py < h)
    pix = py[ok] * w + px[ok]
    vis = zs[ok] >= depth[pix] - tol
    img[pix[vis]] = color
