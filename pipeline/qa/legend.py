"""Keys of a contact sheet: the heat map's colour bar, the part legend and note lines."""

from __future__ import annotations

import numpy as np

from .charts import fmt
from .palette import heat_map
from .text import Text, draw_texts, text_width

_SIZE = 13


def colour_bar(scale, width: int, height: int = 46, background=(1.0, 1.0, 1.0)) -> np.ndarray:
    """The heat map's key: white to dark blue on its log scale, ticked at powers of ten.

    Parameters
    ----------
    scale : (float, float) or None
        :func:`pipeline.qa.palette.heat_scale` of the values shown (None: no deformation).
    background : (3,) float
        The heat tiles' background, shown as a swatch ("no face").
    """
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    texts = [Text("Deformation: each face's largest D_ij to a neighbour (Eq. 4), log scale", (8, 3), _SIZE)]
    x0, y0, y1 = 8, 20, 32
    x1 = max(x0 + 32, min(width - 200, x0 + 520))
    if scale is None:
        texts.append(Text("none: one frame, or every face rigid (all white)", (x0, y0), _SIZE))
        draw_texts(img, texts)
        return img
    lo, hi = np.log10(scale[0]), np.log10(scale[1])
    t = np.linspace(0.0, 1.0, x1 - x0)
    values = 10.0 ** (lo + t * (hi - lo)) if hi > lo else np.where(t > 0.5, scale[1], 0.0)
    ramp = heat_map(values, scale)
    img[y0:y1, x0:x1] = np.round(ramp * 255).astype(np.uint8)[None]
    shapes = [("rectangle", ([x0 - 1, y0 - 1, x1, y1],), {"outline": (90, 90, 90)})]
    ticks = [lo, hi] + [float(p) for p in np.arange(np.ceil(lo), np.floor(hi) + 1) if 0.15 < (p - lo) / max(hi - lo, 1e-12) < 0.85]
    for p in ticks:
        x = x0 + (p - lo) / max(hi - lo, 1e-12) * (x1 - x0 - 1)
        shapes.append(("line", ([x, y1, x, y1 + 3],), {"fill": (90, 90, 90)}))
        anchor = "la" if p == lo else "ra" if p == hi else "ma"
        texts.append(Text(fmt(10.0 ** p), (x, y1 + 3), 11, anchor=anchor))
    sx = x1 + 24
    bg = tuple(int(round(c * 255)) for c in background)
    shapes.append(("rectangle", ([sx, y0 - 1, sx + 18, y1],), {"fill": bg, "outline": (90, 90, 90)}))
    texts.append(Text("background", (sx + 24, y0 - 1), _SIZE))
    draw_texts(img, texts, shapes)
    return img


def legend(colors, faces, errors, width: int, title: str = "Parts") -> np.ndarray:
    """One entry per part: its colour, its number, its face count and its rigidity error.

    Parameters
    ----------
    colors : (K, 3) float64 in [0, 1]
    faces : (K,) int64
    errors : (K,) float64 or None
    """
    K = len(colors)
    entry = "00  0000000 faces  err 0.000"
    cell = text_width(entry, _SIZE) + 34
    cols = max(1, (width - 16) // cell)
    rows = -(-K // cols)
    height = 26 + 20 * rows + 6
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    texts = [Text(f"{title} (number, colour, faces, rigidity error)", (8, 4), _SIZE + 2)]
    shapes = []
    rgb = np.round(np.clip(colors, 0, 1) * 255).astype(np.uint8)
    for k in range(K):  # parts (tens)
        r, c = divmod(k, cols)
        x, y = 8 + c * cell, 26 + 20 * r
        img[y + 2:y + 16, x:x + 22] = rgb[k]
        shapes.append(("rectangle", ([x - 1, y + 1, x + 22, y + 16],), {"outline": (60, 60, 60)}))
        err = "" if errors is None or not np.isfinite(errors[k]) else f"  err {fmt(errors[k])}"
        texts.append(Text(f"{k:>2}  {int(faces[k])} faces{err}", (x + 28, y + 2), _SIZE))
    draw_texts(img, texts, shapes)
    return img


def notes(lines, width: int) -> np.ndarray:
    """A strip with one line of text per note (e.g. large parts that move rigidly)."""
    img = np.full((8 + 18 * len(lines), width, 3), 255, dtype=np.uint8)
    # The built-in face has no em dash.
    draw_texts(img, [Text(line.replace("\u2014", "-"), (8, 4 + 18 * i), _SIZE, color=(120, 40, 0))
                     for i, line in enumerate(lines)])
    return img
