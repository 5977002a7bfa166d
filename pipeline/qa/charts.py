"""Charts under a contact sheet, drawn in numpy with Pillow text: bars per part, error against K,
the heat map's colour bar, the part legend and note lines.

Every chart is an ``(height, width, 3) uint8`` image on white with ticks and labelled axes. The
bars and swatches are filled with the parts' exact colours (tests count those pixels).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .text import Text, draw_texts, text_width

_AXIS = (110, 110, 110)
_GRID = (225, 225, 225)
_TITLE = 15
_TICK = 12
#: Dots of the search steps in the error-against-K chart.
STEP_COLOR = (60, 90, 160)


@dataclass(frozen=True)
class Axes:
    """A plot box in pixels (``x0 < x1``, ``y0 < y1``, y down) and the data range it shows."""

    x0: int
    y0: int
    x1: int
    y1: int
    xlo: float
    xhi: float
    ylo: float
    yhi: float

    def px(self, x):
        return self.x0 + (np.asarray(x, dtype=np.float64) - self.xlo) / (self.xhi - self.xlo) * (self.x1 - self.x0)

    def py(self, y):
        return self.y1 - (np.asarray(y, dtype=np.float64) - self.ylo) / (self.yhi - self.ylo) * (self.y1 - self.y0)


def fmt(x: float) -> str:
    """A short number: 3 significant digits, ``nan`` for NaN."""
    if not np.isfinite(x):
        return "nan"
    return f"{x:.3g}"


def nice_ticks(lo: float, hi: float, n: int = 5) -> np.ndarray:
    """About ``n`` round tick values (steps 1, 2, 2.5 or 5 times a power of ten) in ``[lo, hi]``."""
    span = hi - lo if hi > lo else (abs(hi) or 1.0)
    raw = span / max(1, n)
    mag = 10.0 ** np.floor(np.log10(raw))
    step = next(s * mag for s in (1.0, 2.0, 2.5, 5.0, 10.0) if s * mag >= raw * 0.999)
    start = np.ceil(lo / step - 1e-9) * step
    return np.round(np.arange(start, hi + step * 1e-6, step), 12) + 0.0  # no -0


def _axes_shapes(ax: Axes, yticks, xticks, xlabel: str, ylabel: str):
    """Pillow shapes and texts of the axes: lines, grid, tick labels, axis names."""
    shapes = [("line", ([ax.x0, ax.y1, ax.x1, ax.y1],), {"fill": _AXIS, "width": 1}),
              ("line", ([ax.x0, ax.y0, ax.x0, ax.y1],), {"fill": _AXIS, "width": 1})]
    texts = []
    for v in yticks:
        y = float(ax.py(v))
        shapes.append(("line", ([ax.x0 + 1, y, ax.x1, y],), {"fill": _GRID, "width": 1}))
        shapes.append(("line", ([ax.x0 - 4, y, ax.x0, y],), {"fill": _AXIS, "width": 1}))
        texts.append(Text(fmt(v), (ax.x0 - 6, y), _TICK, anchor="rm"))
    for v, label in xticks:
        x = float(ax.px(v))
        shapes.append(("line", ([x, ax.y1, x, ax.y1 + 4],), {"fill": _AXIS, "width": 1}))
        texts.append(Text(label, (x, ax.y1 + 5), _TICK, anchor="ma"))
    texts.append(Text(xlabel, (ax.x1, ax.y1 + 20), _TICK, anchor="ra"))
    texts.append(Text(ylabel, (ax.x0 + 6, ax.y0 - 2), _TICK, anchor="ls"))
    return shapes, texts


def bar_chart(values, colors, width: int, height: int, title: str = "Rigidity error per part") -> np.ndarray:
    """One bar per part, coloured like it and numbered under it, from 0 to a round maximum.

    A dashed grey line marks the median, labelled with its value. Non-finite values draw as a
    full-height hatched grey bar.
    """
    v = np.asarray(values, dtype=np.float64)
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    K, finite = len(v), np.isfinite(v)
    top = float(np.max(v[finite])) if finite.any() and np.max(v[finite]) > 0 else 1.0
    yticks = nice_ticks(0.0, top, 4)
    ax = Axes(62, 40, width - 16, height - 40, -0.5, max(K, 1) - 0.5, 0.0, max(top, float(yticks[-1])))
    slot = (ax.x1 - ax.x0) / max(K, 1)
    every = max(1, int(np.ceil(text_width("88", _TICK) / max(slot, 1e-9))))
    xticks = [(k, str(k)) for k in range(0, K, every)]
    shapes, texts = _axes_shapes(ax, yticks, xticks, "part", "error")
    texts.append(Text(f"{title}  (worst {fmt(np.max(v[finite])) if finite.any() else 'nan'})", (ax.x0, 6), _TITLE))
    if finite.any():
        med = float(np.median(v[finite]))
        y = float(ax.py(med))
        shapes += [("line", ([x, y, min(x + 5, ax.x1), y],), {"fill": (120, 120, 120), "width": 1})
                   for x in range(ax.x0, ax.x1, 9)]
        texts.append(Text(f"median {fmt(med)}", (ax.x1, y - 2), _TICK, color=(90, 90, 90), anchor="rs"))
    draw_texts(img, [], shapes)  # grid under the bars
    _fill_bars(img, ax, v, colors)
    draw_texts(img, texts)
    return img


def _fill_bars(img, ax: Axes, v, colors) -> None:
    """Bars in the exact part colours with a dark outline (in place); hatched grey where not finite."""
    K, finite = len(v), np.isfinite(v)
    centre = ax.px(np.arange(K))
    half = max(0.5, 0.35 * (ax.x1 - ax.x0) / max(K, 1))
    left, right = np.floor(centre - half).astype(np.int64), np.maximum(np.ceil(centre + half).astype(np.int64), np.floor(centre - half).astype(np.int64) + 1)
    tops = np.where(finite, np.round(ax.py(np.clip(np.nan_to_num(v), 0, ax.yhi))), ax.y0).astype(np.int64)
    rgb = (np.clip(colors, 0, 1) * 255).astype(np.uint8)
    for k in range(K):  # parts (tens), each a rectangle of pixels
        box = img[tops[k]:ax.y1, left[k]:right[k]]
        if not box.size:
            continue
        if finite[k]:
            box[:] = rgb[k % len(rgb)]
            box[0, :] = box[:, 0] = box[:, -1] = 60
        else:
            yy, xx = np.mgrid[0:box.shape[0], 0:box.shape[1]]
            box[(xx + yy) % 6 < 3] = 150


def history_chart(history, width: int, height: int, final=None, title: str = "Rigidity error against the number of parts K") -> np.ndarray:
    """The split / merge search: error after every step against K, and the result on the original mesh.

    Parameters
    ----------
    history : (n, 2) float64
        ``(K, error)`` in step order (report.json's ``part_count.history``; on the coarse mesh
        when there is one).
    final : (int, float), optional
        The result's K and its error on the original mesh (report.json's ``rigidity_error``):
        drawn as a dark red diamond and written out; else the last step is.

    Notes
    -----
    The y axis spans the values shown (padded, round ticks), not 0..max: errors of 3.5-5 fill the
    plot instead of a flat line at the top.
    """
    h = np.asarray(history, dtype=np.float64).reshape(-1, 2)
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    ks, errs = h[:, 0], h[:, 1]
    shown = np.concatenate([errs, [final[1]] if final is not None else []])
    shown = shown[np.isfinite(shown)]
    lo, hi = (float(shown.min()), float(shown.max())) if len(shown) else (0.0, 1.0)
    pad = 0.08 * (hi - lo) if hi > lo else 0.05 * (abs(hi) or 1.0)
    yticks = nice_ticks(lo - pad, hi + pad, 4)
    kmin, kmax = float(min(ks.min(), final[0] if final else ks.min())), float(max(ks.max(), final[0] if final else ks.max()))
    ax = Axes(62, 40, width - 16, height - 40, kmin - 0.5, kmax + 0.5,
              min(lo - pad, float(yticks[0])), max(hi + pad, float(yticks[-1])))
    xt = nice_ticks(kmin, kmax, min(10, int(kmax - kmin) + 1))
    xticks = [(k, str(int(k))) for k in xt if float(k).is_integer()]
    shapes, texts = _axes_shapes(ax, yticks, xticks, "number of parts K", "error")
    texts.append(Text(title, (ax.x0, 6), _TITLE))
    px, py = ax.px(ks), ax.py(np.nan_to_num(errs, nan=ax.ylo))
    if len(h) > 1:
        shapes.append(("line", (list(zip(px.tolist(), py.tolist())),), {"fill": (170, 170, 170), "width": 1}))
    shapes += [("ellipse", ([x - 2.5, y - 2.5, x + 2.5, y + 2.5],), {"fill": STEP_COLOR}) for x, y in zip(px, py)]
    end = final if final is not None else (ks[-1], errs[-1])
    x, y = float(ax.px(end[0])), float(ax.py(end[1]))
    shapes.append(("polygon", ([(x, y - 6), (x + 6, y), (x, y + 6), (x - 6, y)],), {"fill": (170, 20, 20)}))
    where = "on the original mesh" if final is not None else "last step"
    label = f"K={int(end[0])}: {fmt(end[1])} {where}"
    right = x + 10 + text_width(label, _TICK) < ax.x1
    texts.append(Text(label, (x + 10 if right else x - 10, y), _TICK, color=(150, 20, 20), anchor="lm" if right else "rm"))
    texts.append(Text("blue dots: search steps" + (" (coarse mesh)" if final is not None else ""),
                      (ax.x1, 8), _TICK, color=(90, 90, 90), anchor="ra"))
    draw_texts(img, texts, shapes)
    return img
