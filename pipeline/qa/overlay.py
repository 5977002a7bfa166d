"""Text over the Open3D viewer: a status line and a key list drawn as geometry facing the camera.

Open3D's legacy ``Visualizer`` (what the viewer and its tests drive) draws no 2-D text. The text
is set with Pillow (:mod:`pipeline.qa.text`'s face) into a mask, and every horizontal run of its
pixels becomes one quad placed just beyond the near plane, exactly where that run of screen
pixels looks (through the window's current pinhole camera): dark letters with a white halo,
unlit vertex colours like the mesh.
"""

from __future__ import annotations

import numpy as np

from .text import font

#: Letters and their halo.
INK, HALO = (0.05, 0.05, 0.1), (1.0, 1.0, 1.0)
#: Pixel size of the overlay text and its left / top margin.
SIZE, MARGIN = 18, 10


def text_masks(lines, size: int = SIZE):
    """``(ink, halo)`` boolean masks ``(h, w)`` of ``lines`` (one per line), halo around the ink.

    A tab starts a second column, aligned across the lines.
    """
    from PIL import Image, ImageDraw

    f = font(size)
    step = int(round(size * 1.35))
    cells = [line.split("\t", 1) for line in lines]
    tab = max((f.getlength(c[0]) for c in cells if len(c) > 1), default=0.0) + size
    w = int(max(f.getlength(c[0]) if len(c) == 1 else tab + f.getlength(c[1]) for c in cells)) + 8
    h = step * len(lines) + 6
    ink, halo = Image.new("L", (w, h)), Image.new("L", (w, h))
    di, dh = ImageDraw.Draw(ink), ImageDraw.Draw(halo)
    for i, cell in enumerate(cells):
        for x, text in zip((3, 3 + tab), cell):
            dh.text((x, 3 + i * step), text, font=f, fill=255, stroke_width=2, stroke_fill=255)
            di.text((x, 3 + i * step), text, font=f, fill=255)
    ink_mask = np.asarray(ink) >= 90
    return ink_mask, (np.asarray(halo) >= 60) & ~ink_mask


def _runs(mask):
    """``(row, start, stop)`` of every horizontal run of True pixels."""
    padded = np.pad(mask, ((0, 0), (1, 1)))
    d = np.diff(padded.astype(np.int8), axis=1)
    r0, c0 = np.nonzero(d == 1)
    r1, c1 = np.nonzero(d == -1)
    return r0, c0, c1  # starts and stops pair up row by row (both in row-major order)


def overlay_geometry(lines, intrinsic, extrinsic, depth: float, origin=(MARGIN, MARGIN)):
    """Vertices ``(4q, 3)``, triangles ``(2q, 3)`` and vertex colours of the overlay quads.

    Parameters
    ----------
    lines : list of str
    intrinsic : (3, 3) float64
        Pinhole ``K`` of the window (pixels).
    extrinsic : (4, 4) float64
        World to camera (``X_c = R X_w + t``), as Open3D's ``PinholeCameraParameters``.
    depth : float
        Camera-space depth of the quads (just beyond the near plane).
    origin : (int, int)
        Window pixel of the text's top-left corner.
    """
    ink, halo = text_masks(lines)
    K = np.asarray(intrinsic, dtype=np.float64)
    E = np.asarray(extrinsic, dtype=np.float64)
    verts, colors = [], []
    # The halo slightly farther than the ink, so the ink always wins the depth test.
    for mask, color, d in ((halo, HALO, depth * 1.002), (ink, INK, depth)):
        r, c0, c1 = _runs(mask)
        u0, u1 = origin[0] + c0, origin[0] + c1
        v0, v1 = origin[1] + r, origin[1] + r + 1
        corners = np.stack([np.stack(p, axis=1) for p in ((u0, v0), (u1, v0), (u1, v1), (u0, v1))], axis=1)  # (q, 4, 2)
        uv = corners.reshape(-1, 2).astype(np.float64)
        cam = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * d, (uv[:, 1] - K[1, 2]) / K[1, 1] * d, np.full(len(uv), d)], axis=1)
        verts.append((cam - E[:3, 3]) @ E[:3, :3])  # R^T (X_c - t)
        colors.append(np.tile(color, (len(uv), 1)))
    V = np.concatenate(verts)
    q = len(V) // 4
    base = 4 * np.arange(q)[:, None]
    T = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]]).astype(np.int32)
    return V, T, np.concatenate(colors)
