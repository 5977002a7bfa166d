"""Headless contact sheets of a segmented animation (Open3D ``OffscreenRenderer``).

A sheet has one column per sampled frame: row 1 shows the parts in their palette colours, row 2
the per-face deformation heat map (Lee, Wang & Chen 2006, Fig. 2a: each face's largest ``D_ij``
to a neighbour, Eq. 4), and an optional bottom strip a bar chart of the rigidity error per part,
bars coloured like the parts. The camera looks at the reference pose from its side, with "up" from
the plane the character travels in (:func:`view_axes`); every tile is centred on its own frame at
one common scale (:func:`tile_cameras`), so a figure that walks far keeps its size and the columns
are comparable.

Faces are flat-coloured and the shading (a two-sided headlight, computed here) only scales a
face's colour, so every pixel is exactly a shaded face colour or the background, which is what
the tests count.

Two renderers draw the same picture (``backend=``):

* ``"numpy"`` (default): :func:`rasterize`, a vectorised z-buffer in numpy. About 20-60 ms per
  320 x 240 tile of the 16.8k-face horse, deterministic, no graphics stack at all.
* ``"open3d"``: Open3D's ``OffscreenRenderer`` (Filament), unlit, post-processing off, vertices
  duplicated per face. It works headless here on software Vulkan (mesa lavapipe, no display,
  no ``EGL_PLATFORM`` needed), but its latency on this 2-core machine was erratic: 0.3 s to over
  100 s per image depending on the load (a fresh Filament engine per renderer, shader
  compilation and busy threads competing with llvmpipe's). Use it on a machine with a GPU.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from nearrigid.validate import InputError, as_faces, as_frames
from nearrigid.paper.dual_graph import DualGraph, deformation_distance, dual_graph
from nearrigid.unit_frame import unit_frame

from .camera import Camera, frame_camera, tile_cameras
from .palette import heat_colors, part_colors

log = logging.getLogger(__name__)

#: Sheet background (RGB in [0, 1]). Shaded faces never reach it (see ``_SHADE``).
BACKGROUND = (1.0, 1.0, 1.0)
#: Face brightness is ``_SHADE[0] + _SHADE[1] * |n . view|``: at most 0.92, so even a white heat
#: face stays visible on the white background; at least 0.5, so colours stay recognisable.
_SHADE = (0.5, 0.42)
_TEXT_COLOR = np.array([40, 40, 40], dtype=np.uint8)
_LINE_COLOR = (0.08, 0.08, 0.08)
#: Height in pixels of the caption strip above each row of tiles in a sheet.
HEADER = 22


# ----------------------------------------------------------------------------- array helpers


def face_max(pairs, values, n_faces: int) -> np.ndarray:
    """Largest value over each face's dual edges.

    Parameters
    ----------
    pairs : (E, 2) int64
        Adjacent faces.
    values : (E,) float64
        One value per pair, e.g. ``D_ij``.
    n_faces : int

    Returns
    -------
    (n_faces,) float64
        0 for faces with no neighbour.
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    values = np.asarray(values, dtype=np.float64)
    if values.shape != (len(pairs),):
        raise InputError(f"values: expected shape ({len(pairs)},), got {values.shape}")
    out = np.zeros(n_faces)
    np.maximum.at(out, pairs[:, 0], values)
    np.maximum.at(out, pairs[:, 1], values)
    return out


def face_heat(frames, faces, graph: DualGraph | None = None) -> np.ndarray:
    """Each face's largest deformation distance to a neighbour (the paper's Fig. 2a).

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose.
    faces : (m, 3) int64
    graph : DualGraph, optional
        ``dual_graph(frames[0], faces)``, built if not given.

    Returns
    -------
    (m,) float64
        ``max_j D_ij`` (Eq. 4) over the neighbours ``j`` of face ``i``, in inverse units of the
        graph's lengths (of ``frames`` when the graph is built here); zeros for a single frame.

    Notes
    -----
    The gradients are computed in the unit frame of ``frames[0]`` (their cross products
    overflow at 1e154 units); ``D_ij``'s length is ``graph.geod``.
    """
    X = as_frames(frames, min_frames=1)
    F = as_faces(faces, X.shape[1])
    frame = unit_frame(X[0])
    X = frame.to_unit(X)
    length = 1.0
    if graph is None:
        graph, length = dual_graph(X[0], F), frame.scale
    if len(X) < 2:
        return np.zeros(len(F))
    return face_max(graph.pairs, deformation_distance(X, F, graph), len(F)) / length


_face_heat = face_heat  # render_sheet's parameter of the same name shadows it


def boundary_edges(labels, graph: DualGraph) -> np.ndarray:
    """Mesh edges between faces of different parts, ``(B, 2)`` int64 vertex indices."""
    labels = np.asarray(labels)
    cut = labels[graph.pairs[:, 0]] != labels[graph.pairs[:, 1]]
    return graph.edge_vertices[cut]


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


# ----------------------------------------------------------------------------- Open3D rendering


class OffscreenCanvas:
    """Open3D ``OffscreenRenderer`` images of a fixed size.

    Every image gets a new renderer: on software Vulkan (mesa lavapipe), replacing the geometry
    of a live renderer made the next image take 15-70 s of CPU, erratically. A fresh renderer
    (which brings its own Filament engine) took 0.3-1 s per horse tile when the machine was
    quiet, but anywhere from 1 s to over 100 s under load, which is why ``"numpy"`` is the
    default backend.
    """

    def __init__(self, size=(320, 240)):
        import open3d as o3d

        self.width, self.height = _check_size(size)
        self._o3d = o3d
        self._rendering = o3d.visualization.rendering
        self._mesh_material = self._rendering.MaterialRecord()
        self._mesh_material.shader = "defaultUnlit"
        self._line_material = self._rendering.MaterialRecord()
        self._line_material.shader = "unlitLine"
        self._line_material.line_width = 1.5

    def _new_renderer(self):
        renderer = self._rendering.OffscreenRenderer(self.width, self.height)
        scene = renderer.scene
        scene.set_background([*BACKGROUND, 1.0])
        # Unlit, flat colours need none of Filament's lighting machinery, and on software Vulkan
        # its shadow maps and image-based light alone made the first image take 10-70 s of CPU
        # (0.2 s without them, 0.02 s per image after that).
        view = scene.view
        view.set_post_processing(False)
        view.set_shadowing(False, self._rendering.View.ShadowType.PCF)
        view.set_antialiasing(False)
        view.set_ambient_occlusion(False)
        view.set_sample_count(1)
        scene.set_lighting(self._rendering.Open3DScene.LightingProfile.NO_SHADOWS, [0.0, 0.0, -1.0])
        scene.scene.enable_sun_light(False)
        scene.scene.enable_indirect_light(False)
        scene.show_skybox(False)
        return renderer

    def render(self, V, faces, face_colors, camera: Camera, lines=None) -> np.ndarray:
        """Render one image ``(H, W, 3) uint8``; ``face_colors (m, 3)`` are used as given."""
        o3d = self._o3d
        V = np.asarray(V, dtype=np.float64)
        corners = V[faces].reshape(-1, 3)
        mesh = o3d.geometry.TriangleMesh()
        mesh.vertices = o3d.utility.Vector3dVector(corners)
        mesh.triangles = o3d.utility.Vector3iVector(np.arange(len(corners), dtype=np.int32).reshape(-1, 3))
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.repeat(np.clip(face_colors, 0, 1), 3, axis=0))
        renderer = self._new_renderer()
        scene = renderer.scene
        scene.add_geometry("mesh", mesh, self._mesh_material)
        if lines is not None and len(lines):
            ls = o3d.geometry.LineSet()
            # Lift the lines a little towards the camera so the surface does not hide them.
            ls.points = o3d.utility.Vector3dVector(V + camera.forward * 2e-3 * camera.half_height)
            ls.lines = o3d.utility.Vector2iVector(np.asarray(lines, dtype=np.int32))
            ls.paint_uniform_color(_LINE_COLOR)
            scene.add_geometry("lines", ls, self._line_material)
        cam = scene.camera
        cam.set_projection(
            self._rendering.Camera.Projection.Ortho,
            -camera.half_width, camera.half_width, -camera.half_height, camera.half_height,
            1e-3 * camera.depth, 3.0 * camera.depth,
        )
        cam.look_at(camera.center, camera.eye, camera.up)
        img = np.ascontiguousarray(np.asarray(renderer.render_to_image())[..., :3], dtype=np.uint8)
        del scene, renderer
        return img


def _check_size(size) -> tuple[int, int]:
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


def _project(V, camera: Camera, w: int, h: int):
    """Pixel coordinates ``(n, 2)`` (x right, y down, pixel centres at +0.5) and depth towards the camera."""
    right = np.cross(camera.up, camera.forward)
    P = np.asarray(V, dtype=np.float64) - camera.center
    x = (P @ right / camera.half_width * 0.5 + 0.5) * w
    y = (0.5 - P @ camera.up / camera.half_height * 0.5) * h
    return np.stack([x, y], axis=1), P @ camera.forward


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
    A pixel belongs to a triangle when its centre is inside (edge functions of one sign, both
    orientations, so back faces show); the nearest triangle wins. Everything is vectorised over
    (triangle, pixel-in-bounding-box) pairs, in chunks of ``_RASTER_CHUNK``. No anti-aliasing:
    every pixel is exactly a face colour or the background.
    """
    w, h = _check_size(size)
    F = np.asarray(faces, dtype=np.int64)
    xy, z = _project(V, camera, w, h)
    tri = xy[F]  # (m, 3, 2)
    lo = np.ceil(tri.min(axis=1) - 0.5).astype(np.int64)
    hi = np.floor(tri.max(axis=1) - 0.5).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [w - 1, h - 1])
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
        sel = keep[start:stop]
        cnt = count[start:stop]
        t = np.repeat(np.arange(len(sel)), cnt)
        off = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        px = lo[sel[t], 0] + off % bw[start:stop][t]
        py = lo[sel[t], 1] + off // bw[start:stop][t]
        f = sel[t]
        cx, cy = px + 0.5, py + 0.5
        a, b, c = tri[f, 0], tri[f, 1], tri[f, 2]
        # Barycentric weights of the pixel centre (signed areas / triangle area).
        wb = ((cx - a[:, 0]) * e2[f, 1] - (cy - a[:, 1]) * e2[f, 0]) / area[f]
        wc = ((cy - a[:, 1]) * e1[f, 0] - (cx - a[:, 0]) * e1[f, 1]) / area[f]
        wa = 1.0 - wb - wc
        inside = (wa >= 0) & (wb >= 0) & (wc >= 0)
        zf = z[F[f, 0]] * wa + z[F[f, 1]] * wb + z[F[f, 2]] * wc
        pix, zf, f = (py * w + px)[inside], zf[inside], f[inside]
        # Nearest fragment per pixel: sort by pixel, then by decreasing depth towards the camera.
        order = np.lexsort((-zf, pix))
        pix, zf, f = pix[order], zf[order], f[order]
        first = np.flatnonzero(np.concatenate([[True], pix[1:] != pix[:-1]]))
        pix, zf, f = pix[first], zf[first], f[first]
        closer = zf > depth[pix]
        depth[pix[closer]] = zf[closer]
        owner[pix[closer]] = f[closer]
        start = stop

    img = np.empty((w * h, 3), dtype=np.uint8)
    img[:] = np.round(np.asarray(background, dtype=np.float64) * 255).astype(np.uint8)
    hit = owner >= 0
    rgb = np.round(np.clip(np.asarray(face_colors, dtype=np.float64), 0, 1) * 255).astype(np.uint8)
    img[hit] = rgb[owner[hit]]
    if lines is not None and len(lines):
        _draw_lines(img, depth, xy, z, np.asarray(lines, dtype=np.int64), w, h, camera)
    return img.reshape(h, w, 3)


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
    color = np.round(np.asarray(_LINE_COLOR) * 255).astype(np.uint8)
    px = np.floor(pts[:, 0]).astype(np.int64)
    py = np.floor(pts[:, 1]).astype(np.int64)
    ok = (px >= 0) & (px < w) & (py >= 0) & (py < h)
    pix = py[ok] * w + px[ok]
    vis = zs[ok] >= depth[pix] - tol
    img[pix[vis]] = color



#: Renderers :func:`render_frame` and :func:`render_sheet` accept.
BACKENDS = ("numpy", "open3d")


def _renderer(backend: str, size):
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
    w, h = _check_size(size)
    if camera is None:
        camera = frame_camera(X[None], aspect=w / h)
    if shade:
        colors = flat_shade(X, F, colors, camera.forward)
    return _renderer(backend, (w, h))(X, F, colors, camera, lines=lines)


# ----------------------------------------------------------------------------- the sheet


def sample_frames(T: int, n: int) -> np.ndarray:
    """Up to ``n`` frame indices evenly spread over ``0..T-1``, first and last included."""
    return np.unique(np.round(np.linspace(0, T - 1, max(1, min(n, T)))).astype(np.int64))


def render_sheet(
    frames,
    faces,
    labels,
    face_heat=None,
    rigidity_per_part=None,
    path=None,
    n_columns: int = 6,
    size=(320, 240),
    *,
    boundaries: bool = False,
    view_dir=None,
    up=None,
    graph: DualGraph | None = None,
    backend: str = "numpy",
    part_history=None,
) -> np.ndarray:
    """Contact sheet: parts and heat map at frames spread over the animation, plus rigidity bars.

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose.
    faces : (m, 3) int64
    labels : (m,) int64
        Part of every face, ``0..K-1``.
    face_heat : (m,) float64, optional
        Per-face deformation (e.g. :func:`face_heat`); computed from ``frames`` if None.
    rigidity_per_part : (K,) float64, optional
        Rigidity error of every part; adds a bar chart under the two rows.
    path : str or Path, optional
        Where to write the PNG (atomically, :func:`write_png`).
    n_columns : int
        Number of frames shown (fewer if the animation is shorter).
    size : (int, int)
        Width, height of one tile in pixels.
    boundaries : bool
        Draw part boundaries as dark lines in the part row.
    view_dir, up : (3,) float64, optional
        Camera direction and up vector, see :func:`frame_camera`.
    graph : DualGraph, optional
        ``dual_graph(frames[0], faces)`` if already built.
    backend : {"numpy", "open3d"}
        See :func:`render_frame`.
    part_history : sequence of (int, float), optional
        Rigidity error against the number of parts along the part-count search (report.json's
        ``part_count.history``); adds a chart of it (:func:`history_chart`) at the bottom.

    Returns
    -------
    sheet : (H_total, W_total, 3) uint8
        ``W_total = columns * W``. Row ``r`` (0 parts, 1 heat) of tiles spans
        ``y in [r * (HEADER + H) + HEADER, (r + 1) * (HEADER + H))``, each under a caption strip
        of :data:`HEADER` pixels; the chart (``max(120, H // 2)`` pixels) follows if any.
    """
    X = as_frames(frames, min_frames=1)
    F = as_faces(faces, X.shape[1])
    L = check_labels(labels, len(F))
    # Drawn in the reference's unit frame: a picture has no units, and at 1e200 the areas of the
    # heat map and the camera's extents would overflow.
    X = unit_frame(X[0]).to_unit(X)
    w, h = _check_size(size)
    if path is not None:
        _check_png_path(Path(path))
    if int(n_columns) < 1:
        raise InputError(f"n_columns: expected at least 1, got {n_columns}")
    K = int(L.max()) + 1
    if graph is None:
        graph = dual_graph(X[0], F)
    face_heat_values = _face_heat(X, F, graph) if face_heat is None else np.asarray(face_heat, dtype=np.float64)
    if face_heat_values.shape != (len(F),):
        raise InputError(f"face_heat: expected shape ({len(F)},), got {face_heat_values.shape}")
    rigidity = None
    if rigidity_per_part is not None:
        rigidity = np.asarray(rigidity_per_part, dtype=np.float64)
        if rigidity.shape != (K,):
            raise InputError(f"rigidity_per_part: expected shape ({K},) for labels 0..{K - 1}, got {rigidity.shape}")

    colors = part_colors(L, graph.pairs)
    part_rgb = colors[L]
    heat_rgb = heat_colors(face_heat_values)
    lines = boundary_edges(L, graph) if boundaries else None
    chosen = sample_frames(len(X), int(n_columns))
    cameras = tile_cameras(X, chosen.tolist(), aspect=w / h, view_dir=view_dir, up=up)
    draw = _renderer(backend, (w, h))
    top, bottom = [], []
    for t, camera in zip(chosen.tolist(), cameras):
        shade = flat_shade(X[t], F, np.ones((len(F), 3)), camera.forward)
        top.append(draw(X[t], F, part_rgb * shade, camera, lines=lines))
        bottom.append(draw(X[t], F, heat_rgb * shade, camera))
    names = [f"FRAME {t}" for t in chosen.tolist()]
    rows = [
        _row(top, [f"PARTS K={K}  {names[0]}"] + names[1:]),
        _row(bottom, [f"DEFORMATION  {names[0]}"] + names[1:]),
    ]
    if rigidity is not None:
        rows.append(bar_chart(rigidity, colors, width=rows[0].shape[1], height=max(120, h // 2)))
    if part_history is not None and len(part_history):
        rows.append(history_chart(part_history, width=rows[0].shape[1], height=max(120, h // 2)))
    sheet = np.concatenate(rows, axis=0)
    if path is not None:
        write_png(path, sheet)
        log.info("wrote %s (%d x %d, frames %s)", path, sheet.shape[1], sheet.shape[0], chosen.tolist())
    return sheet


def _row(tiles, captions) -> np.ndarray:
    """Tiles side by side under a caption strip of height :data:`HEADER`."""
    h, w = tiles[0].shape[:2]
    strip = np.full((HEADER, w * len(tiles), 3), 255, dtype=np.uint8)
    scale = 2 if w >= 240 else 1
    for c, text in enumerate(captions):
        _draw_text(strip, text[: max(1, (w - 8) // (6 * scale))], c * w + 6, (HEADER - 7 * scale) // 2, scale=scale)
    return np.concatenate([strip, np.concatenate(tiles, axis=1)], axis=0)


def bar_chart(values, colors, width: int, height: int, title: str = "RIGIDITY ERROR PER PART") -> np.ndarray:
    """A numpy-drawn bar chart ``(height, width, 3) uint8``: one bar per part, coloured like it.

    Bars are on a linear scale from 0 to the largest value so that a bad part stands out; a grey
    line marks the median. Non-finite values draw as a full-height hatched grey bar.
    """
    v = np.asarray(values, dtype=np.float64)
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    K = len(v)
    pad_l, pad_r, pad_t, pad_b = 10, 10, 24, 20
    x0, x1, y0, y1 = pad_l, width - pad_r, pad_t, height - pad_b
    finite = np.isfinite(v)
    vmax = float(np.max(v[finite])) if finite.any() else 0.0
    vmax = vmax if vmax > 0 else 1.0
    _draw_text(img, f"{title}  MAX {_fmt(vmax if finite.any() else np.nan)}", pad_l, 4, scale=2)
    img[y1, x0:x1] = 120
    if K == 0:
        return img
    slot = (x1 - x0) / K
    left = x0 + np.floor(np.arange(K) * slot + 0.15 * slot).astype(np.int64)
    right = x0 + np.maximum(np.floor(np.arange(K) * slot + 0.85 * slot).astype(np.int64), left - x0 + 1)
    frac = np.where(finite, np.clip(np.nan_to_num(v) / vmax, 0, 1), 1.0)
    tops = y1 - np.round(frac * (y1 - y0)).astype(np.int64)
    # One mask per bar over the chart box: K is small, pixels are vectorised.
    yy, xx = np.mgrid[0:height, 0:width]
    rgb = (np.clip(colors, 0, 1) * 255).astype(np.uint8)
    for k in range(K):
        inside = (xx >= left[k]) & (xx < right[k]) & (yy >= tops[k]) & (yy < y1)
        if finite[k]:
            img[inside] = rgb[k % len(rgb)]
            edge = inside & ((xx == left[k]) | (xx == right[k] - 1) | (yy == tops[k]))
            img[edge] = 60
        else:
            img[inside & ((xx + yy) % 6 < 3)] = 150
        label, room = str(k), int(right[k] - left[k])
        if room >= 6 * len(label):
            _draw_text(img, label, int(left[k]), y1 + 4, scale=2 if room >= 12 * len(label) else 1)
    if finite.any():
        med = y1 - int(round(np.clip(np.median(v[finite]) / vmax, 0, 1) * (y1 - y0)))
        dash = (np.arange(x0, x1) // 4) % 2 == 0
        img[med, np.arange(x0, x1)[dash]] = 128
    return img


def history_chart(history, width: int, height: int, title: str = "RIGIDITY ERROR AGAINST K") -> np.ndarray:
    """``(height, width, 3) uint8``: the error after every split / merge step against K, in step order.

    Points are joined by grey segments in the order the search visited them; the last one (the
    result) is drawn larger and dark.
    """
    h = np.asarray(history, dtype=np.float64).reshape(-1, 2)
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    pad_l, pad_r, pad_t, pad_b = 40, 20, 24, 20
    x0, x1, y0, y1 = pad_l, width - pad_r, pad_t, height - pad_b
    ks, errs = h[:, 0], h[:, 1]
    emax = float(np.nanmax(errs)) if np.isfinite(errs).any() and np.nanmax(errs) > 0 else 1.0
    klo, khi = float(ks.min()) - 1.0, float(ks.max()) + 1.0
    _draw_text(img, f"{title}  K {int(ks.min())}..{int(ks.max())}  MAX {_fmt(emax)}", pad_l, 4, scale=2)
    img[y1, x0:x1] = 120
    img[y0:y1, x0] = 120
    px = np.round(x0 + (ks - klo) / (khi - klo) * (x1 - x0)).astype(np.int64)
    py = np.round(y1 - np.clip(np.nan_to_num(errs) / emax, 0, 1) * (y1 - y0)).astype(np.int64)
    if len(h) > 1:  # segments sampled densely enough to be unbroken
        s = np.linspace(0.0, 1.0, 2 * max(width, height))[None, :]
        sx = np.round(px[:-1, None] + s * (px[1:] - px[:-1])[:, None]).astype(np.int64).ravel()
        sy = np.round(py[:-1, None] + s * (py[1:] - py[:-1])[:, None]).astype(np.int64).ravel()
        img[np.clip(sy, 0, height - 1), np.clip(sx, 0, width - 1)] = 170
    for r, shade, idx in ((2, 90, slice(None, -1)), (4, 20, slice(-1, None))):
        dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
        yy = np.clip(py[idx, None, None] + dy, 0, height - 1)
        xx = np.clip(px[idx, None, None] + dx, 0, width - 1)
        img[yy, xx] = shade
    _draw_text(img, f"K={int(ks[-1])} {_fmt(errs[-1])}", int(min(px[-1] + 8, width - 80)), int(max(py[-1] - 10, y0)), scale=1)
    return img


def _fmt(x: float) -> str:
    if not np.isfinite(x):
        return "NAN"
    return f"{x:.3G}".replace("E-0", "E-").replace("E+0", "E+")


def encode_png(image) -> bytes:
    """``(H, W, 3) uint8`` as the bytes of an 8-bit RGB PNG (every row "Sub" filtered, deflated)."""
    import struct
    import zlib

    img = np.ascontiguousarray(image, dtype=np.uint8)
    h, w, _ = img.shape
    rows = img.reshape(h, 3 * w)
    # Sub filter: each byte minus the same channel of the pixel to its left (mod 256); flat colour
    # runs become zeros, which deflate well.
    sub = rows.copy()
    sub[:, 3:] -= rows[:, :-3]
    raw = np.concatenate([np.ones((h, 1), dtype=np.uint8), sub], axis=1).tobytes()

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # 8 bits, truecolour, no interlace
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")


def write_png(path, image) -> Path:
    """Write ``(H, W, 3) uint8`` as PNG atomically.

    Through :func:`pipeline.io.atomic.atomic_file` with ``cleanup``: the PNG is built under the
    locked sibling ``NAME.tmp-PID-HEX`` and renamed onto ``path``; one a killed run left behind
    is removed by the next write of ``path``.
    """
    from ..io.atomic import atomic_file

    path = Path(path)
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"{path}: expected an (H, W, 3) image, got shape {img.shape}")
    _check_png_path(path)
    data = encode_png(img)
    with atomic_file(path, "wb", cleanup=True) as f:
        f.write(data)
    return path


def _check_png_path(path: Path) -> None:
    if path.suffix.lower() != ".png":
        raise InputError(f"{path}: expected a .png file name")
    if not path.parent.is_dir():
        raise InputError(f"{path}: folder {path.parent} does not exist")


def read_png(path) -> np.ndarray:
    """Read a PNG written by :func:`write_png` as ``(H, W, 3) uint8``."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    img = np.asarray(o3d.io.read_image(str(path)))
    if img.ndim != 3 or img.shape[2] < 3:
        raise InputError(f"{path}: expected an RGB PNG, got array shape {img.shape}")
    return np.ascontiguousarray(img[..., :3])


# ----------------------------------------------------------------------------- 5x7 bitmap font

# Rows top to bottom, bit 4 is the leftmost pixel. Lower case prints as upper case.
_GLYPHS = {
    "0": "0E 11 13 15 19 11 0E", "1": "04 0C 04 04 04 04 0E", "2": "0E 11 01 02 04 08 1F",
    "3": "1F 02 04 02 01 11 0E", "4": "02 06 0A 12 1F 02 02", "5": "1F 10 1E 01 01 11 0E",
    "6": "06 08 10 1E 11 11 0E", "7": "1F 01 02 04 08 08 08", "8": "0E 11 11 0E 11 11 0E",
    "9": "0E 11 11 0F 01 02 0C", "A": "0E 11 11 1F 11 11 11", "B": "1E 11 11 1E 11 11 1E",
    "C": "0E 11 10 10 10 11 0E", "D": "1C 12 11 11 11 12 1C", "E": "1F 10 10 1E 10 10 1F",
    "F": "1F 10 10 1E 10 10 10", "G": "0E 11 10 17 11 11 0F", "H": "11 11 11 1F 11 11 11",
    "I": "0E 04 04 04 04 04 0E", "J": "07 02 02 02 02 12 0C", "K": "11 12 14 18 14 12 11",
    "L": "10 10 10 10 10 10 1F", "M": "11 1B 15 15 11 11 11", "N": "11 11 19 15 13 11 11",
    "O": "0E 11 11 11 11 11 0E", "P": "1E 11 11 1E 10 10 10", "Q": "0E 11 11 11 15 12 0D",
    "R": "1E 11 11 1E 14 12 11", "S": "0F 10 10 0E 01 01 1E", "T": "1F 04 04 04 04 04 04",
    "U": "11 11 11 11 11 11 0E", "V": "11 11 11 11 11 0A 04", "W": "11 11 11 15 15 15 0A",
    "X": "11 11 0A 04 0A 11 11", "Y": "11 11 11 0A 04 04 04", "Z": "1F 01 02 04 08 10 1F",
    ".": "00 00 00 00 00 0C 0C", "-": "00 00 00 1F 00 00 00", "+": "00 04 04 1F 04 04 00",
    "=": "00 00 1F 00 1F 00 00", ":": "00 0C 0C 00 0C 0C 00", "/": "00 01 02 04 08 10 00",
    "(": "02 04 08 08 08 04 02", ")": "08 04 02 02 02 04 08", "%": "18 19 02 04 08 13 03",
    ",": "00 00 00 00 0C 04 08", "_": "00 00 00 00 00 00 1F", " ": "00 00 00 00 00 00 00",
}
_UNKNOWN = "1F 11 11 11 11 11 1F"


def _glyph(ch: str) -> np.ndarray:
    rows = [int(b, 16) for b in _GLYPHS.get(ch.upper(), _UNKNOWN).split()]
    return ((np.array(rows)[:, None] >> np.arange(4, -1, -1)) & 1).astype(bool)


def text_mask(text: str, scale: int = 1) -> np.ndarray:
    """Boolean ``(7 * scale, 6 * scale * len(text))`` mask of ``text`` in the 5x7 font."""
    if not text:
        return np.zeros((7 * scale, 0), dtype=bool)
    cells = [np.pad(_glyph(c), ((0, 0), (0, 1))) for c in text]
    return np.kron(np.concatenate(cells, axis=1), np.ones((scale, scale), dtype=bool)).astype(bool)


def _draw_text(img: np.ndarray, text: str, x: int, y: int, scale: int = 1, color=_TEXT_COLOR) -> None:
    """Draw ``text`` into ``img`` (in place, clipped) with its top-left corner at ``(x, y)``."""
    mask = text_mask(text, scale)
    H, W = img.shape[:2]
    h = min(mask.shape[0], H - y)
    w = min(mask.shape[1], W - x)
    if h <= 0 or w <= 0 or x < 0 or y < 0:
        return
    region = img[y : y + h, x : x + w]
    region[mask[:h, :w]] = color
