"""Part colours: one fixed palette of well-separated colours, neighbouring parts never alike.

Used by the result writers (``segments.ply``), the transfer job and the QA views; it lives here, at
the pipeline's top level, so that ``pipeline.io`` never imports ``pipeline.qa``. Colours are
assigned by a greedy colouring of the part adjacency graph: neighbouring parts never share a
colour, and where the palette runs out, a repeated colour sits far apart on the figure.
"""

from __future__ import annotations

import numpy as np

from nearrigid.validate import InputError

# Twelve colours picked by farthest-point sampling in CIE Lab over an sRGB grid, starting away from
# white, greys and black, with a distance that is the minimum over brightness scalings 0.55..1 of
# either colour (shading only scales a face colour, so colours must differ in more than
# brightness), then thinned so that every pair is at least 100 apart in RGB (0..255): twenty
# colours had pairs only 48 apart (two blues), which a reader takes for one colour. The order is
# the sampling order, so the first K colours are as far apart as the palette allows.
#: ``(12, 3)`` float64 in [0, 1]: the base part palette.
PALETTE = np.array(
    [
        [0.000, 0.000, 1.000], [0.000, 1.000, 0.000], [1.000, 0.000, 0.000], [1.000, 0.118, 0.706],
        [1.000, 0.824, 0.000], [0.000, 0.471, 0.941], [0.000, 1.000, 0.765], [1.000, 0.471, 0.529],
        [0.882, 1.000, 0.588], [0.941, 0.647, 1.000], [0.471, 1.000, 1.000], [0.235, 0.529, 0.235],
    ],
    dtype=np.float64,
)

#: Two parts this many part-adjacency hops apart (or more) count as far apart on the figure.
_FAR_HOPS = 4

#: Neighbouring parts' colours are at least this far apart in RGB (0..255) whenever the palette
#: allows it (every pair of :data:`PALETTE` is 100 or more apart).
MIN_NEIGHBOUR_RGB = 80.0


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
    """A fixed, distinguishable colour per part: touching parts never share one, repeats sit far apart.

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
    Greedy graph colouring, largest degree first (Welsh-Powell order). While ``K <= len(PALETTE)``
    every part gets its own colour from the first ``K``. Beyond that a part takes, among the
    colours no neighbour uses (and at least :data:`MIN_NEIGHBOUR_RGB` from its neighbours'), the
    one whose other parts are the most part-adjacency hops away (up to 4: farther counts the
    same), so a repeated colour is far apart on the figure (head and rump, not head and neck);
    ties go to the least used colour, then to the one farthest in CIE Lab from the neighbours'
    colours, then to palette order. When a part's neighbours use
    every colour, darker / paler shades are added. Deterministic.
    """
    labels = np.asarray(labels)
    if labels.ndim != 1 or len(labels) == 0:
        raise InputError(f"labels: expected a non-empty (m,) array, got shape {labels.shape}")
    if not np.issubdtype(labels.dtype, np.integer) or labels.min() < 0:
        raise InputError(f"labels: expected non-negative integer part labels, got dtype {labels.dtype}, min {labels.min()}")
    K = int(labels.max()) + 1
    adj = part_adjacency(labels, pairs)
    hops = _part_hops(adj, K)
    neighbours = [np.flatnonzero(hops[k] == 1) for k in range(K)]
    order = np.lexsort((np.arange(K), -np.array([len(nb) for nb in neighbours])))
    palette = _extended_palette(K)
    choice = np.full(K, -1, dtype=np.int64)
    for part in order.tolist():
        taken = choice[neighbours[part]]
        taken = taken[taken >= 0]
        cand = _candidates(palette, taken, K)
        if not len(cand):
            palette = _extended_palette(len(palette) + len(PALETTE))
            cand = _candidates(palette, taken, K)
        choice[part] = _best_colour(palette, cand, taken, hops[part], choice)
    return palette[choice].copy()


def _part_hops(adj, K: int) -> np.ndarray:
    """``(K, K)`` part-adjacency hops (``K + 1`` between unconnected pieces); K is tens, not faces."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import shortest_path

    A = sp.coo_matrix((np.ones(len(adj)), (adj[:, 0], adj[:, 1])), shape=(K, K)) if len(adj) else sp.coo_matrix((K, K))
    hops = shortest_path(A.tocsr(), unweighted=True, directed=False)
    return np.where(np.isfinite(hops), hops, K + 1)


def _candidates(palette, taken, K: int) -> np.ndarray:
    """Colours no neighbour uses; those at least :data:`MIN_NEIGHBOUR_RGB` from theirs if any are."""
    n = min(K, len(PALETTE)) if K <= len(PALETTE) else len(palette)
    cand = np.setdiff1d(np.arange(n), taken)
    if len(cand) and len(taken):
        far = np.linalg.norm((palette[cand, None] - palette[None, taken]) * 255, axis=2).min(axis=1) >= MIN_NEIGHBOUR_RGB
        if far.any():
            cand = cand[far]
    base = cand[cand < len(PALETTE)]
    return base if len(base) else cand  # shades only when every base colour is taken nearby


def _best_colour(palette, cand, taken, hops_row, choice) -> int:
    """The candidate whose users are the most hops away, then farthest in Lab from ``taken``."""
    users = choice[None, :] == cand[:, None]  # (c, K)
    # Beyond _FAR_HOPS parts apart a repeat reads as another part: then the least used colour.
    spread = np.minimum(np.where(users, hops_row[None, :], np.inf).min(axis=1), _FAR_HOPS)
    count = users.sum(axis=1)
    if len(taken):
        lab = _srgb_to_lab(palette)
        dist = np.linalg.norm(lab[cand, None, :] - lab[None, taken, :], axis=2).min(axis=1)
    else:
        dist = np.zeros(len(cand))
    return int(cand[np.lexsort((cand, -np.round(dist, 6), count, -spread))[0]])
