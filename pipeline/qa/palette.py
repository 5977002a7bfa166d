"""Colours for looking at segmentations: a part palette and the deformation heat map.

Part colours come from one fixed palette of well-separated colours, assigned by a greedy colouring
of the part adjacency graph so that neighbouring parts never share a colour (and, while the palette
lasts, no two parts do). The heat map goes from white (rigid) to dark blue (deforming), as in
Lee, Wang & Chen 2006, Fig. 2a, on a logarithmic scale clipped at robust percentiles because the
per-face deformation values are heavy-tailed.
"""

from __future__ import annotations

import numpy as np

from nearrigid.validate import InputError

from ..colors import (MIN_NEIGHBOUR_RGB, PALETTE, _extended_palette, _srgb_to_lab, part_adjacency,  # noqa: F401
                      part_colors)  # re-exported: the QA views' names

#: White to dark blue control points of the heat map (value 0, 1/3, 2/3, 1).
HEAT_STOPS = np.array(
    [[1.0, 1.0, 1.0], [0.62, 0.76, 1.0], [0.12, 0.36, 0.92], [0.02, 0.06, 0.42]], dtype=np.float64
)

#: Colour for faces whose heat value is NaN (unknown).
HEAT_NAN_COLOR = np.array([0.6, 0.6, 0.6])


def heat_scale(values, lo_percentile: float = 5.0, hi_percentile: float = 99.0, decades: float = 3.0):
    """The ``(lo, hi)`` values :func:`heat_colors` maps to white and to darkest blue (None if all 0 / NaN)."""
    v = np.asarray(values, dtype=np.float64)
    x = np.maximum(v[np.isfinite(v)], 0.0)
    if not len(x):
        return None
    hi = float(np.percentile(x, hi_percentile))
    if hi <= 0:
        return None
    return max(float(np.percentile(x, lo_percentile)), hi * 10.0 ** (-decades)), hi


def heat_colors(values, lo_percentile: float = 5.0, hi_percentile: float = 99.0, decades: float = 3.0) -> np.ndarray:
    """White-to-blue colours for non-negative, heavy-tailed values (Fig. 2a of the paper).

    Parameters
    ----------
    values : (m,) float64
        E.g. each face's largest ``D_ij`` to a neighbour (Eq. 4). Negative values count as 0;
        NaN gets :data:`HEAT_NAN_COLOR`.
    lo_percentile, hi_percentile : float
        Values at or below the low percentile are white, at or above the high one darkest blue.
    decades : float
        Dynamic range of the log scale: values below ``hi / 10**decades`` are white, so float
        noise on rigid parts (``1e-30`` next to ``1``) does not stretch the scale.

    Returns
    -------
    colors : (m, 3) float64 in [0, 1]
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1:
        raise InputError(f"values: expected shape (m,), got {v.shape}")
    if not 0 <= lo_percentile < hi_percentile <= 100:
        raise InputError(f"percentiles: expected 0 <= lo < hi <= 100, got {lo_percentile}, {hi_percentile}")
    return heat_map(v, heat_scale(v, lo_percentile, hi_percentile, decades))


def heat_map(values, scale) -> np.ndarray:
    """``(m, 3)`` heat colours of ``values`` on a fixed ``scale = (lo, hi)`` (None: all white).

    ``lo`` and below is white, ``hi`` and above darkest blue, log-linear between; NaN is
    :data:`HEAT_NAN_COLOR`, ``+inf`` darkest blue.
    """
    v = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(v)
    out = np.tile(HEAT_NAN_COLOR, (len(v), 1))
    out[np.isposinf(v)] = HEAT_STOPS[-1]
    if scale is None:
        out[finite] = HEAT_STOPS[0]
        return out
    lo, hi = scale
    logx = np.log10(np.maximum(np.maximum(v[finite], 0.0), lo))
    lo_log, hi_log = np.log10(lo), np.log10(hi)
    if hi_log - lo_log < 1e-12:
        # Constant above the floor: only the values above it light up.
        t = (logx > lo_log).astype(np.float64)
    else:
        t = np.clip((logx - lo_log) / (hi_log - lo_log), 0.0, 1.0)
    out[finite] = _ramp(t)
    return out


def _ramp(t: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation of :data:`HEAT_STOPS` at ``t`` in [0, 1]."""
    s = t * (len(HEAT_STOPS) - 1)
    i = np.minimum(s.astype(np.int64), len(HEAT_STOPS) - 2)
    w = (s - i)[:, None]
    return HEAT_STOPS[i] * (1 - w) + HEAT_STOPS[i + 1] * w
