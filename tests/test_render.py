"""Palette, heat map and headless contact sheets (Open3D OffscreenRenderer on software Vulkan).

The sheet checks look at the pixels: which part colours are visible, how much is background,
whether the heat row really shows something else than the part row, and where the bars are.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nearrigid.validate import InputError
from nearrigid.paper.dual_graph import deformation_distance, dual_graph
from pipeline.qa.palette import HEAT_STOPS, PALETTE, _srgb_to_lab, heat_colors, part_adjacency, part_colors
from pipeline.qa.camera import Camera, frame_camera, tile_cameras, view_axes
from pipeline.qa.heat import face_heat, face_max
from pipeline.qa.image_io import read_png, write_png
from pipeline.qa.backends import render_frame
from pipeline.qa.raster import rasterize
from pipeline.qa.charts import bar_chart
from pipeline.qa.render import HEADER, HEAT_BACKGROUND, render_sheet, sample_frames

REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- pixel helpers


def tiles(sheet, size, row):
    """The tiles of one row (0 parts, 1 heat) of a sheet, ``(c, H, W, 3)``."""
    w, h = size
    y0 = row * (HEADER + h) + HEADER
    strip = sheet[y0 : y0 + h]
    return np.stack([strip[:, c * w : (c + 1) * w] for c in range(sheet.shape[1] // w)])


def background(img, color=(255, 255, 255)):
    return np.all(img == color, axis=-1)


HEAT_BG = tuple(int(round(c * 255)) for c in HEAT_BACKGROUND)


def match_colors(pixels, colors, tol=0.025):
    """Index of the colour each pixel is a shaded copy of (same r:g:b ratios), or -1."""
    p = pixels.reshape(-1, 3).astype(np.float64)
    s = p.sum(axis=1, keepdims=True)
    chroma = np.divide(p, s, out=np.zeros_like(p), where=s > 0)
    ref = colors / colors.sum(axis=1, keepdims=True)
    d = np.linalg.norm(chroma[:, None, :] - ref[None], axis=2)
    best = d.argmin(axis=1)
    # The brightness must also be a shade of that colour (0.5..0.92 of it), not any grey-ish blend.
    scale = p.max(axis=1) / (255 * colors[best].max(axis=1))
    ok = (d[np.arange(len(p)), best] < tol) & (scale > 0.45) & (scale < 0.97)
    return np.where(ok, best, -1)


def visible_parts(part_tiles, colors, min_pixels=15):
    fg = ~background(part_tiles)
    idx = match_colors(part_tiles[fg], colors)
    counts = np.bincount(idx[idx >= 0], minlength=len(colors))
    return counts >= min_pixels, idx


def check_sheet(sheet, size, labels, colors, rigidity):
    K = int(labels.max()) + 1
    top, bottom = tiles(sheet, size, 0), tiles(sheet, size, 1)
    # The camera frames the whole motion: something in every tile, never the whole tile, and
    # nothing cut off at a tile border.
    for tile, bg_color in [(t, (255, 255, 255)) for t in top] + [(t, HEAT_BG) for t in bottom]:
        bg = background(tile, bg_color)
        assert 0.3 < bg.mean() < 0.98, bg.mean()
        assert bg[0].all() and bg[-1].all() and bg[:, 0].all() and bg[:, -1].all()
    seen, idx = visible_parts(top, colors)
    # Some small parts hide behind others in a side view; most must show, none extra exists.
    assert seen.sum() >= K - 2, (seen.sum(), K)
    fg_top = ~background(top)
    dark = np.all(top[fg_top] < 60, axis=-1)  # boundary lines, if drawn
    assert (idx[~dark] >= 0).mean() > 0.9  # the rest of the mesh is part colours (and the part numbers)
    # The heat row shows other colours: almost no pixel there is a part colour...
    fg_bottom = ~background(bottom, HEAT_BG)
    idx_heat = match_colors(bottom[fg_bottom], colors)
    assert (idx_heat >= 0).mean() < 0.25, (idx_heat >= 0).mean()
    # ...and it is white-to-blue: blue never weaker than red where the mesh is.
    heat_px = bottom[fg_bottom].astype(int)
    assert np.mean(heat_px[:, 2] >= heat_px[:, 0] - 3) > 0.97
    # Same silhouettes in both rows (same camera and poses; boundary lines may poke out a
    # pixel at the outline), different colours.
    # (the first tile's skeleton joints may too)
    assert (fg_top[1:] != fg_bottom[1:]).mean() < 0.01
    assert np.abs(top.astype(int) - bottom.astype(int))[fg_top].mean() > 30
    if rigidity is not None:
        # The sheet ends with the bar chart (no history given).
        chart = bar_chart(rigidity, colors, sheet.shape[1], max(160, size[1] // 2))
        np.testing.assert_array_equal(sheet[-len(chart):], chart)
        # Every bar is drawn in its part's colour, the tallest at the worst part (parts whose colour
        # another part shares are left out: their bars cannot be told apart by colour).
        rgb = (colors * 255).astype(np.uint8)
        heights = np.array([np.all(chart == rgb[k], axis=-1).sum(axis=0).max() for k in range(K)])
        assert heights.argmax() == int(np.argmax(rigidity))
        unique = np.array([np.all(colors == colors[k], axis=1).sum() == 1 for k in range(K)])
        nonzero = (rigidity > 0.02 * rigidity.max()) & unique
        assert (heights[nonzero] > 0).all()
        order = np.argsort(rigidity[nonzero])
        assert np.all(np.diff(heights[nonzero][order]) >= -1)  # bar heights grow with the error


# ----------------------------------------------------------------------------- palette


def _rgb_gaps(colors, adj):
    return np.linalg.norm((colors[adj[:, 0]] - colors[adj[:, 1]]) * 255, axis=1)


def test_part_colors_all_distinct_and_neighbours_far_apart(quadruped):
    F, L = quadruped.faces, quadruped.face_parts
    pairs = dual_graph(quadruped.frames[0], F).pairs
    K = int(L.max()) + 1
    adj = part_adjacency(L, pairs)
    assert len(adj) >= K - 1  # a connected skeleton
    # Up to len(PALETTE) parts: every part its own palette colour, the K best-separated ones.
    few = np.minimum(L, len(PALETTE) - 1)
    colors = part_colors(few, pairs)
    k = len(PALETTE)
    assert len(np.unique(colors, axis=0)) == k and {tuple(c) for c in colors} == {tuple(c) for c in PALETTE}
    # More parts: neighbours at least 80 apart in RGB, a repeated colour at least 3 parts apart.
    colors = part_colors(L, pairs)
    assert colors.shape == (K, 3) and np.all((colors >= 0) & (colors <= 1))
    assert _rgb_gaps(colors, adj).min() >= 80
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import shortest_path

    hops = shortest_path(coo_matrix((np.ones(len(adj)), (adj[:, 0], adj[:, 1])), shape=(K, K)), unweighted=True,
                         directed=False)
    same = np.all(colors[:, None] == colors[None], axis=2) & ~np.eye(K, dtype=bool)
    assert K > len(PALETTE) and same.any() and hops[same].min() >= 3, hops[same].min()
    np.testing.assert_array_equal(part_colors(L, pairs), colors)  # fixed, not random
    lab = _srgb_to_lab(colors)
    assert np.linalg.norm(lab[adj[:, 0]] - lab[adj[:, 1]], axis=1).min() > 15


def test_part_colors_more_parts_than_palette():
    # A 9 x 9 grid of parts (4-neighbours) and a clique of 26 parts.
    g = np.arange(81).reshape(9, 9)
    pairs = np.concatenate([np.stack([g[:, :-1].ravel(), g[:, 1:].ravel()], 1), np.stack([g[:-1].ravel(), g[1:].ravel()], 1)])
    colors = part_colors(np.arange(81), pairs)
    assert np.all(np.any(colors[pairs[:, 0]] != colors[pairs[:, 1]], axis=1))
    assert len(np.unique(colors, axis=0)) <= len(PALETTE)  # reuse when it can
    clique = np.array([(a, b) for a in range(26) for b in range(a + 1, 26)])
    colors = part_colors(np.arange(26), clique)
    assert len(np.unique(colors, axis=0)) == 26  # the palette grows when it must


def test_part_colors_rejects_bad_labels():
    with pytest.raises(InputError, match="labels"):
        part_colors(np.array([0, -1, 2]), np.zeros((0, 2), dtype=np.int64))
    with pytest.raises(InputError, match="pairs"):
        part_colors(np.array([0, 1, 2]), np.array([[0, 3]]))


def test_heat_colors_white_to_blue_robust_to_outliers():
    rng = np.random.default_rng(0)
    v = np.concatenate([rng.lognormal(3, 1.5, 2000), [3e5, 1e7]])  # heavy tail like the horse
    c = heat_colors(v)
    order = np.argsort(v)
    # Monotone: more deformation, darker (no lighter step along the sorted values).
    assert np.all(np.diff(c[order].sum(axis=1)) <= 1e-12)
    np.testing.assert_allclose(c[np.argmin(v)], HEAT_STOPS[0], atol=1e-12)
    np.testing.assert_allclose(c[np.argmax(v)], HEAT_STOPS[-1], atol=1e-12)
    # The outliers do not squash the rest to white: the middle half spans a good part of the ramp.
    mid = c[order[500:1500]].sum(axis=1)
    assert mid.max() - mid.min() > 0.6  # a max-normalised scale would give ~0
    assert np.all(c[:, 2] >= c[:, 0])  # blue, never red
    # Float noise on rigid faces next to real deformation stays white (log scale is clipped).
    c2 = heat_colors(np.array([1e-30, 2e-30, 5e-31] * 30 + [1.0, 2.0, 3.0]))
    np.testing.assert_allclose(c2[:90], 1.0, atol=1e-12)
    assert c2[-1].sum() < 1.0
    np.testing.assert_allclose(heat_colors(np.zeros(5)), 1.0)
    np.testing.assert_allclose(heat_colors(np.array([np.nan, 1.0]))[0], [0.6, 0.6, 0.6])


def test_face_max_matches_a_loop():
    rng = np.random.default_rng(1)
    pairs = np.sort(rng.integers(0, 30, size=(80, 2)), axis=1)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    vals = rng.random(len(pairs))
    expect = np.zeros(32)
    for (i, j), v in zip(pairs, vals):
        expect[i] = max(expect[i], v)
        expect[j] = max(expect[j], v)
    np.testing.assert_allclose(face_max(pairs, vals, 32), expect, rtol=0, atol=0)


def test_face_heat_is_largest_dij(two_bone):
    X, F = two_bone.frames, two_bone.faces
    g = dual_graph(X[0], F)
    D = deformation_distance(X, F, g)
    heat = face_heat(X, F)
    np.testing.assert_allclose(heat, face_max(g.pairs, D, len(F)), rtol=1e-12)
    # Rigid bones, bent joint: the seam faces carry the heat.
    L = two_bone.face_parts
    seam = np.zeros(len(F), bool)
    cut = L[g.pairs[:, 0]] != L[g.pairs[:, 1]]
    seam[g.pairs[cut].ravel()] = True
    assert np.median(heat[seam]) > 100 * max(np.median(heat[~seam]), 1e-12)


def test_frame_camera_contains_every_pose(quadruped):
    X = quadruped.frames
    cam = frame_camera(X, aspect=4 / 3)
    right = np.cross(cam.up, cam.forward)
    P = X.reshape(-1, 3) - cam.center
    assert np.abs(P @ right).max() <= cam.half_width * 0.97
    assert np.abs(P @ cam.up).max() <= cam.half_height * 0.97
    np.testing.assert_allclose(cam.half_width / cam.half_height, 4 / 3, rtol=1e-12)
    # Tight on at least one axis (the margin is 4 % per side).
    fill = max(np.abs(P @ right).max() / cam.half_width, np.abs(P @ cam.up).max() / cam.half_height)
    assert fill > 0.85


def test_sample_frames():
    np.testing.assert_array_equal(sample_frames(48, 6), [0, 9, 19, 28, 38, 47])
    np.testing.assert_array_equal(sample_frames(3, 6), [0, 1, 2])
    np.testing.assert_array_equal(sample_frames(1, 6), [0])


# ----------------------------------------------------------------------------- rendering


def _square_camera(half=1.0):
    return Camera(center=np.zeros(3), forward=np.array([0.0, 0.0, 1.0]), up=np.array([0.0, 1.0, 0.0]),
                  half_width=half, half_height=half, depth=10.0)


def test_rasterize_coverage_and_depth_order():
    # Two axis-aligned squares seen from +z: the far one (z=-1) covers [-0.5, 0.5]^2, the near
    # one (z=+1) covers [0, 1] x [0, 1]. 100 x 100 pixels over [-1, 1]^2: 50 px per unit.
    V = np.array([[-0.5, -0.5, -1], [0.5, -0.5, -1], [0.5, 0.5, -1], [-0.5, 0.5, -1],
                  [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], dtype=np.float64)
    F = np.array([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6]])  # the near square wound backwards
    colors = np.array([[1, 0, 0], [1, 0, 0], [0, 0, 1], [0, 0, 1]], dtype=np.float64)
    img = rasterize(V, F, colors, _square_camera(), size=(100, 100))
    red = np.all(img == [255, 0, 0], axis=-1)
    blue = np.all(img == [0, 0, 255], axis=-1)
    assert red.sum() + blue.sum() + background(img).sum() == 100 * 100
    assert blue.sum() == 50 * 50  # the near square, whole (pixel centres strictly inside)
    assert red.sum() == 50 * 50 - 25 * 25  # the far one minus the quarter hidden behind
    # Screen y points down: the near square is in the upper-right quadrant.
    assert blue[:50, 50:].all() and not blue[50:].any() and not blue[:, :50].any()
    # Swap depths: now the red square hides the blue one's corner.
    V2 = V.copy()
    V2[:, 2] *= -1
    img2 = rasterize(V2, F, colors, _square_camera(), size=(100, 100))
    assert np.all(img2 == [255, 0, 0], axis=-1).sum() == 50 * 50
    # Tiny chunks give the same image (chunking over triangles is exact).
    import pipeline.qa.raster as R

    old = R._RASTER_CHUNK
    try:
        R._RASTER_CHUNK = 700
        np.testing.assert_array_equal(rasterize(V, F, colors, _square_camera(), size=(100, 100)), img)
    finally:
        R._RASTER_CHUNK = old


def test_rasterize_agrees_with_open3d(two_bone):
    """The default numpy renderer and Open3D's OffscreenRenderer draw the same pixels."""
    X, F, L = two_bone.frames, two_bone.faces, two_bone.face_parts
    colors = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])[L]
    a = render_frame(X[-1], F, colors, size=(200, 160), shade=False, backend="numpy")
    b = render_frame(X[-1], F, colors, size=(200, 160), shade=False, backend="open3d")
    fa, fb = ~background(a), ~background(b)
    assert 0.05 < fa.mean() < 0.9
    assert (fa != fb).mean() < 0.002
    assert np.all(a == b, axis=-1)[fa & fb].mean() > 0.995


def test_render_frame_exact_colors(two_bone):
    X, F, L = two_bone.frames, two_bone.faces, two_bone.face_parts
    colors = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    img = render_frame(X[-1], F, colors[L], size=(200, 160), shade=False)
    assert img.shape == (160, 200, 3) and img.dtype == np.uint8
    fg = ~background(img)
    assert 0.05 < fg.mean() < 0.9
    px = img[fg].astype(int)
    red = np.all(px == [255, 0, 0], axis=1).mean()
    blue = np.all(px == [0, 0, 255], axis=1).mean()
    # Unshaded, unlit, no post-processing: pixels are the face colours exactly (a few edge blends).
    assert red > 0.25 and blue > 0.25 and red + blue > 0.97
    shaded = render_frame(X[-1], F, colors[L], size=(200, 160))
    np.testing.assert_array_equal(~background(shaded), fg)
    assert shaded[fg].max() <= int(0.92 * 255) + 1 and shaded[fg].astype(int).sum() < img[fg].astype(int).sum()


def test_sheet_of_the_bundled_default(tmp_path):
    d = np.load(REPO / "data" / "default.npz")
    X, F, L = d["frames"].astype(np.float64), d["faces"].astype(np.int64), d["face_parts"].astype(np.int64)
    K = int(L.max()) + 1
    rigidity = np.linspace(0.01, 0.05, K)
    rigidity[K // 2] = 0.4  # one bad part
    size = (240, 180)
    path = tmp_path / "sheet.png"
    sheet = render_sheet(X, F, L, None, rigidity, path, n_columns=4, size=size)
    assert sheet.shape[1] == 4 * 240 and sheet.shape[0] > 2 * (HEADER + 180) + 160
    np.testing.assert_array_equal(read_png(path), sheet)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sheet.png"]  # no temp file left
    colors = part_colors(L, dual_graph(X[0], F).pairs)
    check_sheet(sheet, size, L, colors, rigidity)
    # Columns are different poses.
    top = tiles(sheet, size, 0)
    assert np.abs(top[0].astype(int) - top[-1].astype(int)).mean() > 5


def test_sheet_of_horse_gallop(shared_data, tmp_path):
    from pipeline.io.readers import read_animation

    d = shared_data / "horse-gallop"
    files = [d / "horse-gallop.obj"] + [d / f"{i:04d}.obj" for i in (1, 9, 17, 25, 33, 41)]
    anim = read_animation(files, reference=files[0])
    X, F = anim.frames, anim.faces
    # Any reasonable labelling will do here: bins of the reference centroids along the body
    # (z) and the height (y), renumbered.
    c = X[0][F].mean(axis=1)
    raw = np.digitize(c[:, 2], np.quantile(c[:, 2], [0.25, 0.5, 0.75])) * 3 + np.digitize(c[:, 1], [0.45, 0.9])
    L = np.unique(raw, return_inverse=True)[1].astype(np.int64)
    K = int(L.max()) + 1
    assert 8 <= K <= 12
    size = (260, 200)
    sheet = render_sheet(X, F, L, None, None, tmp_path / "horse.png", n_columns=3, size=size, boundaries=True)
    assert sheet.shape[1] == 3 * 260 and sheet.shape[0] > 2 * (HEADER + 200)
    colors = part_colors(L, dual_graph(X[0], F).pairs)
    # Boundary lines are dark: they cover a little of the part row and match no part colour.
    top = tiles(sheet, size, 0)
    dark = np.all(top < 60, axis=-1).mean()
    assert 0.001 < dark < 0.08
    check_sheet(sheet, size, L, colors, None)


def test_sheet_rejects_bad_arrays(two_bone, tmp_path):
    X, F, L = two_bone.frames, two_bone.faces, two_bone.face_parts
    with pytest.raises(InputError, match="labels"):
        render_sheet(X, F, L[:-1])
    with pytest.raises(InputError, match="rigidity_per_part"):
        render_sheet(X, F, L, None, np.ones(5))
    with pytest.raises(InputError, match="face_heat"):
        render_sheet(X, F, L, np.ones(3))
    with pytest.raises(InputError, match="does not exist"):
        render_sheet(X, F, L, path=tmp_path / "missing" / "s.png", n_columns=1, size=(64, 64))
    with pytest.raises(InputError, match="size"):
        render_sheet(X, F, L, size=(0, 10))


# ----------------------------------------------------------------------------- travelling characters


def walker(z_up: bool, n_frames: int = 12):
    """A figure 2 high and 0.3 wide, bending at its middle while walking a circle of radius 3.

    ``nearrigid.testing.synthetic.two_bone_bend`` (a bar along x bending about z) stood on its end, then
    each frame turned to face along the circle and moved onto it; ``z_up`` turns the whole scene
    so that +z is up instead of +y. Returns frames, faces, part labels.
    """
    from nearrigid.testing.synthetic import two_bone_bend

    bar = two_bone_bend(n_frames=n_frames, angle_deg=45.0)
    X = bar.frames * [1.0, 0.75, 0.75]  # 2 long, 0.3 wide
    X = X @ np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # x -> y: standing, bending in x-y
    X[..., 1] += 1.0  # feet on the floor
    theta = 2 * np.pi * np.arange(n_frames) / n_frames
    c, s = np.cos(theta), np.sin(theta)
    # Yaw about y by -theta (facing along the circle), then onto the circle in the x-z floor.
    yaw = np.zeros((n_frames, 3, 3))
    yaw[:, 0, 0], yaw[:, 0, 2], yaw[:, 1, 1], yaw[:, 2, 0], yaw[:, 2, 2] = c, -s, 1.0, s, c
    X = np.einsum("tab,tvb->tva", yaw, X) + (3.0 * np.stack([c, np.zeros(n_frames), s], axis=1))[:, None]
    if z_up:
        X = X @ np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # y -> z, z -> -y
    return X, bar.faces, bar.face_parts


def silhouette(tile, color=(255, 255, 255)):
    """Height and width in pixels of the non-background region of a tile."""
    fg = ~background(tile, color)
    rows, cols = np.flatnonzero(fg.any(axis=1)), np.flatnonzero(fg.any(axis=0))
    return int(np.ptp(rows)) + 1, int(np.ptp(cols)) + 1


@pytest.mark.parametrize("z_up", [False, True], ids=["y-up", "z-up"])
def test_a_walker_is_drawn_from_the_side_at_one_scale(z_up, tmp_path):
    X, F, L = walker(z_up)
    assert np.ptp(X[0], axis=0)[2 if z_up else 1] == pytest.approx(2.0, abs=0.1)
    size = (160, 160)
    sheet = render_sheet(X, F, L, None, None, tmp_path / "walker.png", n_columns=6, size=size)
    for row, color in ((0, (255, 255, 255)), (1, HEAT_BG)):
        for tile in tiles(sheet, size, row):
            h, w = silhouette(tile, color)
            assert h > 1.4 * w, (h, w)  # standing, seen from the side (from above it is a blob)
            # Framed on the figure, not on the 6-unit circle it walks: it fills the tile's height.
            assert h > 0.75 * size[1], h
            bg = background(tile, color)
            assert bg[0].all() and bg[-1].all() and bg[:, 0].all() and bg[:, -1].all()  # nothing cut off


def test_sheet_is_the_same_at_any_coordinate_scale(two_bone):
    X, F, L = two_bone.frames, two_bone.faces, two_bone.face_parts
    size = (96, 72)
    base = render_sheet(X, F, L, None, None, None, n_columns=3, size=size)
    heat = face_heat(X, F)
    assert heat.max() > 0
    for s in (1e-200, 1e200):
        np.testing.assert_allclose(face_heat(X * s, F) * s, heat, rtol=1e-9, atol=1e-12 * heat.max())  # inverse length
        sheet = render_sheet(X * s + 7.0 * s, F, L, None, None, None, n_columns=3, size=size)
        assert (np.abs(sheet.astype(int) - base.astype(int)).max(axis=-1) > 2).mean() < 1e-3, s


def box_animation(extent, path):
    """A box of the given extents (corners as vertices) translated along ``path (T, 3)``."""
    corners = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], dtype=float) * extent
    return corners[None] + np.asarray(path, dtype=float)[:, None]


@pytest.mark.parametrize("extent, path, up", [
    ((0.4, 1.5, 1.7), np.zeros((5, 3)), 1),                                     # a Y-up horse in place
    ((0.4, 0.3, 1.8), np.zeros((5, 3)), 2),                                     # a Z-up figure in place
    ((0.3, 0.3, 2.0), 3 * np.c_[np.cos(np.arange(8)), np.sin(np.arange(8)), np.zeros(8)], 2),  # walks a circle in x-y
    ((0.3, 2.0, 0.3), 3 * np.c_[np.cos(np.arange(8)), np.zeros(8), np.sin(np.arange(8))], 1),  # walks a circle in x-z
    ((1.7, 0.4, 1.5), np.c_[np.zeros(6), np.linspace(0, 5, 6), np.zeros(6)], 2),  # walks straight along y: z is up
])
def test_view_axes_up_from_the_reference_and_the_path(extent, path, up):
    X = box_animation(extent, path)
    u, d = view_axes(X)
    np.testing.assert_array_equal(u, np.eye(3)[up])
    # Seen from the side: mostly along the thinnest horizontal axis, raised 15 degrees.
    assert d @ u == pytest.approx(np.sin(np.radians(15.0)), abs=1e-12)
    # Mostly along the thinnest horizontal axis, unless it walks a circle: then the camera
    # looks at the way it travels (the chord from the first to the last frame), as for a biped.
    travel = X[-1].mean(axis=0) - X[0].mean(axis=0)
    side = min((k for k in range(3) if k != up), key=lambda k: extent[k])
    if np.linalg.norm(travel) < 0.5 * max(extent) or extent[side] < sorted(extent)[1]:
        assert abs(d[side]) > 0.8
    else:
        assert d @ travel / np.linalg.norm(travel) > 0.8


def test_tile_cameras_centre_every_frame_at_one_scale(quadruped):
    X = quadruped.frames + np.linspace(0, 20, len(quadruped.frames))[:, None, None] * [1.0, 0.0, 0.0]
    chosen = [0, 5, 10, 15]
    cams = tile_cameras(X, chosen, aspect=4 / 3)
    assert len({(c.half_width, c.half_height) for c in cams}) == 1
    fills = []
    for t, cam in zip(chosen, cams):
        right = np.cross(cam.up, cam.forward)
        P = X[t] - cam.center
        x, y = np.abs(P @ right).max(), np.abs(P @ cam.up).max()
        assert x <= cam.half_width * 0.97 and y <= cam.half_height * 0.97  # nothing cut off
        fills.append(max(x / cam.half_width, y / cam.half_height))
    assert max(fills) > 0.9  # the largest frame fills its tile: the 20-unit travel is not in the frame


def test_png_round_trips_exactly_and_a_killed_writers_temporary_is_removed(tmp_path):
    import subprocess
    import sys

    rng = np.random.default_rng(3)
    # Random bytes make every Sub-filter difference wrap around 256 somewhere; a flat band checks
    # the runs of zeros; odd sizes check the row stride.
    img = rng.integers(0, 256, (37, 51, 3)).astype(np.uint8)
    img[5:9] = [250, 3, 128]
    path = tmp_path / "sheet.png"
    write_png(path, img)
    np.testing.assert_array_equal(read_png(path), img)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stray = tmp_path / f"sheet.png.tmp-{dead.pid}-0d0d0d0d"  # a run killed while writing
    stray.write_bytes(b"\x89PNG half")
    write_png(path, img[::-1])
    np.testing.assert_array_equal(read_png(path), img[::-1])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sheet.png"]
    with pytest.raises(InputError, match="sheet.png"):
        write_png(path, img[..., :2])
    np.testing.assert_array_equal(read_png(path), img[::-1])  # a refused write leaves the file as it was


# ----------------------------------------------------------------------------- numbers, legend, notes


def test_every_visible_part_is_numbered_where_it_shows():
    from pipeline.qa.camera import tile_cameras
    from pipeline.qa.raster import face_buffer
    from pipeline.qa.render import MIN_LABEL_PIXELS, label_positions

    d = np.load(REPO / "data" / "default.npz")
    X, F, L = d["frames"].astype(np.float64), d["faces"].astype(np.int64), d["face_parts"].astype(np.int64)
    K = int(L.max()) + 1
    size = (320, 240)
    sheet = render_sheet(X, F, L, None, None, None, n_columns=3, size=size, skeleton=False)
    from nearrigid.unit_frame import unit_frame

    U = unit_frame(X[0]).to_unit(X)
    chosen = sample_frames(len(X), 3)
    cams = tile_cameras(U, chosen.tolist(), aspect=size[0] / size[1])
    for c, (t, cam) in enumerate(zip(chosen.tolist(), cams)):
        owner = face_buffer(U[t], F, cam, size).owner
        part_px = np.where(owner >= 0, L[np.maximum(owner, 0)], -1)
        visible = np.flatnonzero(np.bincount(part_px[part_px >= 0], minlength=K) >= MIN_LABEL_PIXELS)
        pos = label_positions(owner, L)
        assert sorted(pos[:, 0].tolist()) == visible.tolist()  # every visible part, once
        tile = tiles(sheet, size, 0)[c]
        for k, x, y in pos:
            assert part_px[y, x] == k  # the number sits on its own part...
            # ...and is drawn there: black ink (and its white halo) in a box around the position.
            box = tile[max(0, y - 8):y + 9, max(0, x - 10):x + 11]
            assert np.all(box < 40, axis=-1).sum() >= 6, (c, k)


def test_sheet_colours_of_touching_parts_stay_80_apart_and_notes_name_large_rigid_parts():
    from nearrigid.testing.biped import walking_biped

    from pipeline.qa.legend import notes
    from pipeline.report import rigid_large_parts

    anim = walking_biped(n_frames=8, target_faces=2500)
    X, F, L = anim.frames, anim.faces, anim.face_parts
    pairs = dual_graph(X[0], F).pairs
    adj = part_adjacency(L, pairs)
    colors = part_colors(L, pairs)
    assert np.linalg.norm((colors[adj[:, 0]] - colors[adj[:, 1]]) * 255, axis=1).min() >= 80
    # The legend's swatches are those colours, exactly.
    K = int(L.max()) + 1
    rigidity = np.full(K, 0.5)
    rigidity[0] = 0.1  # the torso: large and rigid
    sheet = render_sheet(X, F, L, None, rigidity, None, n_columns=2, size=(200, 200))
    rgb = np.round(colors * 255).astype(np.uint8)
    below = sheet[2 * (HEADER + 200):]
    for k in range(K):
        assert np.all(below == rgb[k], axis=-1).sum() >= 14 * 22, k
    lines = rigid_large_parts(np.bincount(L, minlength=K) / len(L), rigidity)
    assert lines == [f"part 0: {100 * np.mean(L == 0):.0f} % of the area, moves rigidly in this clip \u2014 not split"] or \
        lines[0].startswith("part 0: ")
    strip = notes(lines, sheet.shape[1])
    # The note strip is in the sheet.
    found = any(np.array_equal(sheet[y:y + len(strip)], strip) for y in range(sheet.shape[0] - len(strip) + 1))
    assert found


def test_history_chart_spans_its_values_and_ends_at_the_original_meshs_error():
    from pipeline.qa.charts import history_chart

    hist = [(5, 4.9), (9, 4.1), (14, 3.7), (24, 3.56)]
    img = history_chart(hist, 900, 240, final=(24, 2.795))
    red = np.all(img == [170, 20, 20], axis=-1)  # the end marker
    ys, xs = np.nonzero(red)
    dots = np.all(img == [60, 90, 160], axis=-1)
    dy = np.nonzero(dots)[0]
    # The y axis is not 0-based: the error range fills most of the plot's height.
    assert dy.min() < 70 and ys.max() > 150 and ys.mean() > dy.max()
    assert abs(xs.mean() - np.nonzero(dots)[1].max()) < 8  # at K = 24, the search's last K
    with_zero = history_chart([(5, 4.9), (24, 3.56)], 900, 240)
    assert not np.array_equal(with_zero, img)
