"""Part colours: one fixed palette of well-separated colours, neighbouring parts never alike.

Used by the result writers (``segments.ply``), the transfer job and the QA views; it lives here, at
the pipeline's top level, so that ``pipeline.io`` never imports ``pipeline.qa``. Colours are
assigned by a greedy colouring of the part adjacency graph so that neighbouring parts never share
a colour (and, while the palette lasts, no two parts do).
"""

from __future__ import annotations

import numpy as np

from nearrigid.validate import InputError

# Twenty colours picked once by farthest-point sampling in CIE Lab over an sRGB grid, starting away
# from white, greys and black, with a distance that is the minimum over brightness scalings 0.55..1
# of either colour: shading only scales a face colour, so colours must differ in more than
# brightness. The worst pair is still about 20 Lab units apart when both are shaded; the order is
# the sampling order, so the first K colours are as far apart as the palette allows.
#: ``(20, 3)`` float64 in [0, 1]: the base part palette.
PALETTE = np.array(
    [
        [0.000, 0.000, 1.000], [0.000, 1.000, 0.000], [1.000, 0.000, 0.000], [1.000, 0.118, 0.706],
        [1.000, 0.824, 0.000], [0.000, 0.471, 0.941], [0.000, 1.000, 0.765], [1.000, 0.471, 0.529],
        [0.882, 1.000, 0.588], [0.941, 0.647, 1.000], [1.000, 0.529, 0.176], [0.000, 0.765, 1.000],
        [0.824, 0.176, 1.000], [0.765, 1.000, 0.059], [1.000, 0.765, 0.529], [0.471, 1.000, 1.000],
        [0.235, 0.529, 0.235], [1.000, 0.000, 0.412], [0.059, 0.294, 0.941], [0.588, 0.647, 0.882],
    ],
    dtype=np.float64,
)

def _srgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """CIE L*a*b* (D65) of sRGB colours ``(k, 3)`` in [0, 1]; distances there track perception."""
    c = np.asarray(rgb, dtype=np.float64)
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    M = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]])
    xyz = lin @ M.T / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack([116 * f[:, 1] - 16, 500 * (f[:, 0] - f[:, 1]), 200 * (f[:, 1] - f[:, 2])], axis=1)


def _extended_palette(n: int) -> np.ndarray:
    """At least ``n`` colours: the base palette, then alternately darker and paler copies of it."""
    blocks = [PALETTE]
    k = 1
    while len(blocks) * len(PALETTE) < n:
        blocks.append(PALETTE * 0.55 ** ((k + 1) // 2) if k % 2 else 1 - (1 - PALETTE) * 0.45 ** (k // 2))
        k += 1
    return np.concatenate(blocks)


def part_adjacency(labels, pairs) -> np.ndarray:
    """Pairs of parts that touch, ``(P, 2)`` int64 with ``a < b``, unique.

    Parameters
    ----------
    labels : (m,) int64
        Part of every face, ``0..K-1``.
    pairs : (E, 2) int64
        Adjacent face pairs (``nearrigid.paper.dual_graph.dual_graph(V, F).pairs``).
    """
    labels = np.asarray(labels, dtype=np.int64)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if len(pairs) and (pairs.min() < 0 or pairs.max() >= len(labels)):
        raise InputError(f"pairs: expected face indices in [0, {len(labels) - 1}], got range [{pairs.min()}, {pairs.max()}]")
    a, b = labels[pairs[:, 0]], labels[pairs[:, 1]]
    cross = a != b
    edges = np.sort(np.stack([a[cross], b[cross]], axis=1), axis=1)
    return np.unique(edges, axis=0) if len(edges) else np.empty((0, 2), dtype=np.int64)


def part_colors(labels, pairs) -> np.ndarray:
    """A fixed, distinguishable colour per part; touching parts never share a colour.

    Parameters
    ----------
    labels : (m,) int64
        Part of every face, ``0..K-1`` (``K = labels.max() + 1``; unused labels still get a colour).
    pairs : (E, 2) int64
        Adjacent face pairs, e.g. ``dual_graph(V, F).pairs``; part adjacency is derived from them.

    Returns
    -------
    colors : (K, 3) float64 in [0, 1]

    Notes
    -----
    Greedy graph colouring, largest degree first (Welsh-Powell order). Each part takes, among the
    palette colours no neighbour uses, the least used so far and among those the one farthest in
    CIE Lab from its neighbours' colours;
    while ``K <= len(PALETTE)`` the candidates are the first ``K`` palette colours not yet taken by
    any part, so all parts differ and the set used is the best-separated one.
    Beyond that, colours are reused only between parts that do not touch, and the palette grows
    with darker / paler shades when a part's neighbours use them all. Deterministic: the same
    labels and adjacency always give the same colours.
    """
    labels = np.asarray(labels)
    if labels.ndim != 1 or len(labels) == 0:
        raise InputError(f"labels: expected a non-empty (m,) array, got shape {labels.shape}")
    if not np.issubdtype(labels.dtype, np.integer) or labels.min() < 0:
        raise InputError(f"labels: expected non-negative integer part labels, got dtype {labels.dtype}, min {labels.min()}")
    K = int(labels.max()) + 1
    adj = part_adjacency(labels, pairs)
    neighbours = [[] for _ in range(K)]
    # Loop over part pairs (a few dozen), never over faces.
    for a, b in adj.tolist():
        neighbours[a].append(b)
        neighbours[b].append(a)
    degree = np.array([len(nb) for nb in neighbours])
    order = np.lexsort((np.arange(K), -degree))

    palette = _extended_palette(K)
    lab = _srgb_to_lab(palette)
    used = np.zeros(len(palette), dtype=np.int64)
    choice = np.full(K, -1, dtype=np.int64)
    all_distinct = K <= len(PALETTE)
    for part in order.tolist():
        taken = {int(choice[nb]) for nb in neighbours[part] if choice[nb] >= 0}
        # While every part can have its own colour, draw from the first K (the best-separated).
        allowed = np.array(
            [c not in taken and not (all_distinct and (used[c] or c >= K)) for c in range(len(palette))]
        )
        if not allowed.any():
            palette = _extended_palette(len(palette) + len(PALETTE))
            lab = _srgb_to_lab(palette)
            used = np.concatenate([used, np.zeros(len(palette) - len(used), dtype=np.int64)])
            allowed = np.concatenate([allowed, np.ones(len(palette) - len(allowed), dtype=bool)])
        cand = np.flatnonzero(allowed)
        if (cand < len(PALETTE)).any():
            cand = cand[cand < len(PALETTE)]  # shades only when every base colour is taken nearby
        if taken:
            t = np.array(sorted(taken))
            dist = np.linalg.norm(lab[cand, None, :] - lab[None, t, :], axis=2).min(axis=1)
        else:
            dist = np.zeros(len(cand))
        # Least used first (beyond 20 parts every palette colour gets its share instead of the
        # four most extreme ones), then farthest from the neighbours, then palette order.
        best = cand[np.lexsort((cand, -np.round(dist, 6), used[cand]))[0]]
        choice[part] = best
        used[best] += 1
    return palette[choice].copy()
