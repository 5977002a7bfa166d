"""Headless contact sheets of a segmented animation.

A sheet has one column per sampled frame: row 1 shows the parts in their palette colours, each
part's number at its visible centre and the skeleton (joints and bones) over the first tile; row
2 the per-face deformation heat map (Lee, Wang & Chen 2006, Fig. 2a: each face's largest ``D_ij``
to a neighbour, Eq. 4) on a tinted background a white face cannot vanish into, with its colour
bar. Below: the part legend (number, colour, faces, error), notes on large parts that move
rigidly, a bar chart of the rigidity error per part and the error against K along the part-count
search. The camera sees the figure from its front or side (:func:`pipeline.qa.camera.view_axes`);
every tile is centred on its own frame at one common scale (:func:`tile_cameras`).

Tiles are drawn by :mod:`pipeline.qa.raster`, charts by :mod:`pipeline.qa.charts` and
:mod:`pipeline.qa.legend`, text by :mod:`pipeline.qa.text`, the file by :mod:`pipeline.qa.image_io`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from nearrigid.validate import InputError, as_faces, as_frames
from nearrigid.paper.dual_graph import DualGraph, dual_graph
from nearrigid.unit_frame import unit_frame

from .camera import tile_cameras
from .charts import bar_chart, history_chart
from .heat import face_heat as _face_heat
from .image_io import check_png_path, write_png
from .legend import colour_bar, legend, notes
from .palette import heat_map, heat_scale, part_colors
from .backends import renderer
from .raster import check_size, face_buffer, flat_shade, project
from .text import Text, draw_texts

log = logging.getLogger(__name__)

#: Height in pixels of the caption strip above each row of tiles in a sheet.
HEADER = 24
#: Background of the heat-map tiles: a warm sand no heat colour (white to blue, shaded grey) is.
HEAT_BACKGROUND = (0.93, 0.86, 0.72)
#: A part's number is drawn where at least this many of its pixels show.
MIN_LABEL_PIXELS = 40


def boundary_edges(labels, graph: DualGraph) -> np.ndarray:
    """Mesh edges between faces of different parts, ``(B, 2)`` int64 vertex indices."""
    labels = np.asarray(labels)
    cut = labels[graph.pairs[:, 0]] != labels[graph.pairs[:, 1]]
    return graph.edge_vertices[cut]


def check_labels(labels, n_faces: int, name: str = "labels") -> np.ndarray:
    """``(m,)`` int64 labels ``>= 0``, kept as given (no renumbering: per-part arrays index them)."""
    arr = np.asarray(labels)
    if arr.shape != (n_faces,):
        raise InputError(f"{name}: expected shape ({n_faces},), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        raise InputError(f"{name}: expected integer part labels, got dtype {arr.dtype}")
    if arr.min() < 0:
        raise InputError(f"{name}: expected labels >= 0, got minimum {arr.min()}")
    return arr.astype(np.int64)


def sample_frames(T: int, n: int) -> np.ndarray:
    """Up to ``n`` frame indices evenly spread over ``0..T-1``, first and last included."""
    return np.unique(np.round(np.linspace(0, T - 1, max(1, min(n, T)))).astype(np.int64))


def label_positions(owner, face_group, min_pixels: int = MIN_LABEL_PIXELS) -> np.ndarray:
    """Where to write each visible group's number: its pixel farthest from any other group.

    Parameters
    ----------
    owner : (H, W) int64
        Face at every pixel, -1 for none (:func:`pipeline.qa.raster.face_buffer`).
    face_group : (m,) int64
        Group of every face (a part, or a part of one figure), ``>= 0``.
    min_pixels : int
        Groups with fewer visible pixels get no number.

    Returns
    -------
    (P, 3) int64
        ``(group, x, y)`` rows: the centre of the largest disc of the group's pixels, so the
        number sits on the part even when the part is a ring or an L.
    """
    from scipy.ndimage import distance_transform_edt

    g = np.where(owner >= 0, np.asarray(face_group)[np.maximum(owner, 0)], -1)
    edge = np.zeros(g.shape, dtype=bool)
    edge[:, 1:] |= g[:, 1:] != g[:, :-1]
    edge[:, :-1] |= g[:, 1:] != g[:, :-1]
    edge[1:] |= g[1:] != g[:-1]
    edge[:-1] |= g[1:] != g[:-1]
    edge[[0, -1]] = edge[:, [0, -1]] = True
    dist = distance_transform_edt(~edge)
    flat_g, flat_d = g.ravel(), dist.ravel()
    count = np.bincount(flat_g[flat_g >= 0], minlength=int(max(flat_g.max(), 0)) + 1)
    order = np.lexsort((-flat_d, flat_g))
    first = order[np.concatenate([[True], flat_g[order][1:] != flat_g[order][:-1]])]
    first = first[(flat_g[first] >= 0) & (count[np.maximum(flat_g[first], 0)] >= min_pixels)]
    y, x = np.divmod(first, g.shape[1])
    return np.stack([flat_g[first], x, y], axis=1).astype(np.int64)


def _numbers(positions, K: int, size: int) -> list:
    return [Text(str(int(grp) % K), (int(x), int(y)), size, (0, 0, 0), "mm", halo=(255, 255, 255))
            for grp, x, y in positions]


def _skeleton_shapes(skeleton, camera, w: int, h: int) -> list:
    """Pillow shapes of bones (parent to child) and joints, projected by ``camera``."""
    xy, _ = project(skeleton.joints, camera, w, h)
    shapes = []
    for k, p in enumerate(np.asarray(skeleton.parents).tolist()):  # joints (tens)
        if p >= 0:
            line = [float(xy[p, 0]), float(xy[p, 1]), float(xy[k, 0]), float(xy[k, 1])]
            shapes.append(("line", (line,), {"fill": (255, 255, 255), "width": 5}))
            shapes.append(("line", (line,), {"fill": (20, 20, 20), "width": 2}))
    r = max(3.0, 0.012 * min(w, h))
    shapes += [("ellipse", ([x - r, y - r, x + r, y + r],), {"fill": (20, 20, 20), "outline": (255, 255, 255), "width": 2})
               for x, y in xy.tolist()]
    return shapes


def _row(tiles, captions) -> np.ndarray:
    """Tiles side by side under a caption strip of height :data:`HEADER`."""
    h, w = tiles[0].shape[:2]
    strip = np.full((HEADER, w * len(tiles), 3), 255, dtype=np.uint8)
    draw_texts(strip, [Text(text, (c * w + 6, HEADER // 2), 14, anchor="lm") for c, text in enumerate(captions)])
    return np.concatenate([strip, np.concatenate(tiles, axis=1)], axis=0)


@dataclass(frozen=True)
class SheetOptions:
    """What :func:`render_sheet` draws besides the tiles (see its parameters)."""

    boundaries: bool = False
    view_dir: object = None
    up: object = None
    backend: str = "numpy"
    part_history: object = None
    final_error: float | None = None
    figures: object = None
    skeleton: bool = True


def _sheet_inputs(frames, faces, labels, face_heat, rigidity_per_part, path, n_columns, size, graph):
    """Checked arrays in the reference's unit frame, the dual graph, the heat and the rigidity."""
    X = as_frames(frames, min_frames=1)
    F = as_faces(faces, X.shape[1])
    L = check_labels(labels, len(F))
    # Drawn in the reference's unit frame: a picture has no units, and at 1e200 the areas of the
    # heat map and the camera's extents would overflow.
    X = unit_frame(X[0]).to_unit(X)
    check_size(size)
    if path is not None:
        check_png_path(path)
    if int(n_columns) < 1:
        raise InputError(f"n_columns: expected at least 1, got {n_columns}")
    K = int(L.max()) + 1
    if graph is None:
        graph = dual_graph(X[0], F)
    heat = _face_heat(X, F, graph) if face_heat is None else np.asarray(face_heat, dtype=np.float64)
    if heat.shape != (len(F),):
        raise InputError(f"face_heat: expected shape ({len(F)},), got {heat.shape}")
    rigidity = None
    if rigidity_per_part is not None:
        rigidity = np.asarray(rigidity_per_part, dtype=np.float64)
        if rigidity.shape != (K,):
            raise InputError(f"rigidity_per_part: expected shape ({K},) for labels 0..{K - 1}, got {rigidity.shape}")
    return X, F, L, graph, heat, rigidity


def _figures(figures, m: int) -> np.ndarray:
    if figures is None:
        return np.zeros(m, dtype=np.int64)
    return check_labels(figures, m, name="figures")


def _tiles(X, F, L, colors, heat_rgb, chosen, size, opts: SheetOptions, graph, figures):
    """The parts and heat tiles of the chosen frames, numbered, the first with the skeleton."""
    w, h = size
    cameras = tile_cameras(X, chosen.tolist(), aspect=w / h, view_dir=opts.view_dir, up=opts.up)
    lines = boundary_edges(L, graph) if opts.boundaries else None
    draw = None if opts.backend == "numpy" else renderer(opts.backend, size)
    K = len(colors)
    group = L + K * figures
    top, bottom = [], []
    for i, (t, camera) in enumerate(zip(chosen.tolist(), cameras)):
        buf = face_buffer(X[t], F, camera, size)
        shade = flat_shade(X[t], F, np.ones((len(F), 3)), camera.forward)
        if draw is None:
            part, heat = buf.paint(colors[L] * shade, lines=lines), buf.paint(heat_rgb * shade, background=HEAT_BACKGROUND)
        else:
            part, heat = draw(X[t], F, colors[L] * shade, camera, lines=lines), draw(X[t], F, heat_rgb * shade, camera)
            heat[buf.owner < 0] = np.round(np.asarray(HEAT_BACKGROUND) * 255).astype(np.uint8)
        shapes = _skeleton_shapes(_skeleton(X[0], F, L, figures), camera, w, h) if (i == 0 and opts.skeleton) else []
        draw_texts(part, _numbers(label_positions(buf.owner, group), K, max(11, min(18, h // 14))), shapes)
        top.append(part)
        bottom.append(heat)
    return top, bottom


def _skeleton(V, F, L, figures):
    """The part skeleton (:func:`nearrigid.rig.skeleton.part_skeleton`) of the first figure."""
    from nearrigid.rig.skeleton import part_skeleton

    first = figures == 0
    return part_skeleton(V, F[first], L[first])


def _rigid_notes(V, F, L, figures, rigidity) -> list[str]:
    from ..report import rigid_large_parts

    if rigidity is None:
        return []
    first = figures == 0
    tri = V[F[first]]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    part_area = np.bincount(L[first], weights=area, minlength=len(rigidity))
    return rigid_large_parts(part_area / max(part_area.sum(), 1e-300), rigidity)


def render_sheet(frames, faces, labels, face_heat=None, rigidity_per_part=None, path=None, n_columns: int = 6,
                 size=(320, 240), *, graph: DualGraph | None = None, **options) -> np.ndarray:
    """Contact sheet: parts and heat map at frames spread over the animation, legend and charts.

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose.
    faces : (m, 3) int64
    labels : (m,) int64
        Part of every face, ``0..K-1``.
    face_heat : (m,) float64, optional
        Per-face deformation (e.g. :func:`pipeline.qa.heat.face_heat`); computed if None.
    rigidity_per_part : (K,) float64, optional
        Rigidity error of every part: in the legend, the notes and a bar chart.
    path : str or Path, optional
        Where to write the PNG (atomically, :func:`pipeline.qa.image_io.write_png`).
    n_columns : int
        Number of frames shown (fewer if the animation is shorter).
    size : (int, int)
        Width, height of one tile in pixels.
    graph : DualGraph, optional
        ``dual_graph(frames[0], faces)`` (in the reference's unit frame) if already built.
    **options
        :class:`SheetOptions`: ``boundaries`` (dark lines between parts), ``view_dir`` (a
        direction or a name of :data:`pipeline.qa.camera.VIEWS`) and ``up``, ``backend``
        (``"numpy"`` or ``"open3d"``), ``part_history`` (report.json's ``part_count.history``,
        ``(K, error)`` pairs: the error-against-K chart), ``final_error`` (report.json's
        ``rigidity_error``, on the original mesh: the chart's end point), ``figures`` (``(m,)``
        figure of every face, e.g. 0 source / 1 target: numbers per part and figure, the
        skeleton of figure 0), ``skeleton`` (draw it over the first tile).

    Returns
    -------
    sheet : (H_total, W_total, 3) uint8
        ``W_total = columns * W``. Row ``r`` (0 parts, 1 heat) of tiles spans
        ``y in [r * (HEADER + H) + HEADER, (r + 1) * (HEADER + H))``, each under a caption strip
        of :data:`HEADER` pixels; the colour bar, legend, notes and charts follow.
    """
    opts = SheetOptions(**options)
    X, F, L, graph, heat, rigidity = _sheet_inputs(frames, faces, labels, face_heat, rigidity_per_part, path,
                                                   n_columns, size, graph)
    size = check_size(size)
    figures = _figures(opts.figures, len(F))
    colors = part_colors(L, graph.pairs)
    scale = heat_scale(heat)
    chosen = sample_frames(len(X), int(n_columns))
    top, bottom = _tiles(X, F, L, colors, heat_map(heat, scale), chosen, size, opts, graph, figures)
    names = [f"frame {t}" for t in chosen.tolist()]
    rows = [_row(top, [f"Parts K={len(colors)}   {names[0]}"] + names[1:]),
            _row(bottom, [f"Deformation   {names[0]}"] + names[1:])]
    width = rows[0].shape[1]
    rows.append(colour_bar(scale, width, background=HEAT_BACKGROUND))
    rows.append(legend(colors, np.bincount(L, minlength=len(colors)), rigidity, width))
    lines = _rigid_notes(X[0], F, L, figures, rigidity)
    if lines:
        rows.append(notes(lines, width))
    chart_h = max(160, size[1] // 2)
    if rigidity is not None:
        rows.append(bar_chart(rigidity, colors, width=width, height=chart_h))
    if opts.part_history is not None and len(opts.part_history):
        final = None if opts.final_error is None else (len(colors), float(opts.final_error))
        rows.append(history_chart(opts.part_history, width=width, height=chart_h, final=final))
    sheet = np.concatenate(rows, axis=0)
    if path is not None:
        write_png(path, sheet)
        log.info("wrote %s (%d x %d, frames %s)", path, sheet.shape[1], sheet.shape[0], chosen.tolist())
    return sheet
