"""Orthographic cameras for contact sheets and the viewer: which way is up, where to look from.

A sheet looks at the reference pose from its side, with "up" from the plane the character
travels in (:func:`view_axes`), never from the box the whole motion sweeps (a figure walking a
circle sweeps a box flattest along its own vertical, which put the camera above it). Every tile
is centred on its own frame at one common scale (:func:`tile_cameras`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nearrigid.validate import InputError


@dataclass(frozen=True)
class Camera:
    """An orthographic camera: looks along ``-forward`` at ``center``, ``up`` is screen-up.

    ``half_width`` / ``half_height`` are the half extents of the visible rectangle in world units.
    """

    center: np.ndarray
    forward: np.ndarray
    up: np.ndarray
    half_width: float
    half_height: float
    depth: float

    @property
    def eye(self) -> np.ndarray:
        return self.center + self.forward * self.depth


#: The centroid path spans a plane (the floor a character walks or turns on) when its second
#: principal extent reaches this fraction of the reference pose's largest extent; a smaller bob
#: or sway (a gallop in place) says nothing about the vertical.
_PLANE_EXTENT = 0.5
#: The path is a line (a walk straight ahead) when its first principal extent reaches this fraction.
_LINE_EXTENT = 0.5
#: A path's normal or direction names a coordinate axis when within this angle of it (degrees).
_AXIS_DEGREES = 30.0
#: The side view is turned this much about ``up`` and raised this much (degrees) so depth reads.
_AZIMUTH, _ELEVATION = 25.0, 15.0


#: A figure travels (and faces its travel) when its centroid moves this fraction of its size.
_TRAVEL = 0.5
#: Feet: the lowest ``_SOLE`` of the height, against the band up to ``_ANKLE`` above it; the
#: toes point forward when the soles' centre sits this fraction of the size ahead of the ankles'.
_SOLE, _ANKLE, _FEET_SHIFT = 0.04, 0.12, 0.01
#: Head: a figure longer than tall (a quadruped) faces the end its top ``_HEAD`` of height
#: leans to, when that is this fraction of its length off its centre.
_HEAD, _HEAD_SHIFT = 0.1, 0.08
#: A reference pose this many times longer along z than along x and y stands on z (a person is
#: 2.5-3.5 times taller than wide; Sumner's Y-up lion, lying along z, is 2.1 times longer).
_TALL = 2.4
#: Views ``--view`` names besides an explicit ``X,Y,Z`` direction.
VIEWS = ("auto", "front", "side", "back", "top")


def _up_axis(X, extent, size) -> int:
    """The vertical axis: from the plane or line the centroid travels in, else the pose's shape."""
    path = X.mean(axis=1)
    if len(path) >= 2:
        P = path - path.mean(axis=0)
        _, _, axes = np.linalg.svd(P, full_matrices=False)
        axes = np.vstack([axes, np.cross(axes[0], axes[1]) if len(axes) > 1 else np.zeros(3)])[:3]
        spread = np.ptp(P @ axes.T, axis=0)
        cos_max = np.cos(np.radians(_AXIS_DEGREES))
        if len(spread) > 1 and spread[1] >= _PLANE_EXTENT * size:
            k = int(np.argmax(np.abs(axes[2])))
            if k in (1, 2) and abs(axes[2, k]) >= cos_max:
                return k
        elif spread[0] >= _LINE_EXTENT * size:
            k = int(np.argmax(np.abs(axes[0])))
            if k in (1, 2) and abs(axes[0, k]) >= cos_max:
                return 3 - k  # travelling along y: z is up, and the other way round
    if extent[2] >= _TALL * max(extent[0], extent[1]):
        return 2  # much taller along z than across: a standing figure, z up
    return 2 if extent[1] <= min(extent[0], extent[2]) else 1


def facing(frames, up) -> np.ndarray | None:
    """The horizontal direction a figure faces, ``(3,)`` unit, or None when nothing tells.

    Parameters
    ----------
    frames : (T, n, 3) float64
    up : (3,) float64
        Unit vertical.

    Notes
    -----
    In this order: the way its centroid travels from the first to the last frame (a walk); for a
    figure longer than tall, the end its top leans to (a quadruped's head); else the way its
    soles stick out beyond its ankles (a biped's toes).
    """
    X = np.asarray(frames, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64)
    flat = lambda v: v - np.outer(v @ up, up) if np.ndim(v) == 2 else v - (v @ up) * up  # noqa: E731
    V = X[0]
    size = float(np.ptp(V, axis=0).max()) or 1.0
    travel = flat(X[-1].mean(axis=0) - X[0].mean(axis=0))
    if np.linalg.norm(travel) >= _TRAVEL * size:
        return travel / np.linalg.norm(travel)
    h = V @ up
    height = float(np.ptp(h)) or 1.0
    H = flat(V)
    long_axis = np.linalg.svd(H - H.mean(axis=0), full_matrices=False)[2][0]
    length = float(np.ptp(H @ long_axis))
    if length > height:
        lean = (H[h >= h.max() - _HEAD * height].mean(axis=0) - H.mean(axis=0)) @ long_axis
        return np.sign(lean) * long_axis if abs(lean) >= _HEAD_SHIFT * length else None
    sole = h <= h.min() + _SOLE * height
    ankle = (h > h.min() + _SOLE * height) & (h <= h.min() + _ANKLE * height)
    if not sole.any() or not ankle.any():
        return None
    toes = H[sole].mean(axis=0) - H[ankle].mean(axis=0)
    return toes / np.linalg.norm(toes) if np.linalg.norm(toes) >= _FEET_SHIFT * size else None


def view_axes(frames, view="auto") -> tuple[np.ndarray, np.ndarray]:
    """The ``up`` and ``view_dir`` of a sheet: the figure from its front or side, never from behind.

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose.
    view : {"auto", "front", "side", "back", "top"} or (3,) float64
        ``auto``: when the way it faces is known (:func:`facing`), from its front if it is
        thinner front to back than across (a person), else from its side (a horse); otherwise
        along the horizontal axis the reference pose is thinnest along. Turned 25 degrees about
        ``up`` towards its front and raised 15 degrees. ``front`` / ``side`` /
        ``back``: from that side, turned and raised the same way; ``top``: from above. A vector:
        the direction from the scene to the camera.

    Returns
    -------
    up : (3,) float64
        ``+y`` or ``+z``: the normal of the plane the centroid travels in, when it spans one (a
        character walking a circle); else the axis the centroid does not travel along, when it
        travels along ``y`` or ``z``; else ``+z`` when the reference pose is 2.4 times longer
        along ``z`` than across (a standing figure) or thinnest along ``y`` (ties included), else
        ``+y``.
    view_dir : (3,) float64
        Direction from the scene to the camera.

    Notes
    -----
    Decided on the reference pose and the path of the per-frame vertex centroid, never on the
    box swept by the whole motion: a figure that walks a circle sweeps a box that is flattest
    along its own vertical, which used to put the camera above it.
    """
    X = np.asarray(frames, dtype=np.float64)
    extent = np.ptp(X[0], axis=0)
    size = float(extent.max()) or 1.0
    # Equal extents (a square cross-section) must tie exactly, not by round-off.
    extent = np.round(extent / size, 6)
    up_axis = _up_axis(X, extent, size)
    up = np.eye(3)[up_axis]
    if not isinstance(view, str):
        d = np.asarray(view, dtype=np.float64).reshape(3)
        if not np.linalg.norm(d) > 0:
            raise InputError(f"view: expected a non-zero direction, got {tuple(d)}")
        return up, d / np.linalg.norm(d)
    if view not in VIEWS:
        raise InputError(f"view: expected one of {', '.join(VIEWS)} or X,Y,Z, got {view!r}")
    others = [k for k in range(3) if k != up_axis]
    thin = np.eye(3)[min(others, key=lambda k: (extent[k], k))]
    front = facing(X, up)
    known = front is not None
    if not known:  # nothing tells: the long horizontal axis, + side
        front = np.cross(up, thin)
    side = np.cross(up, front)
    if view == "top":
        return up, up
    if view == "auto" and known:  # thinner front to back (a person) than across (a horse): from the front
        across = side * (np.sign(side @ thin) or 1.0)
        base = front if np.ptp(X[0] @ front) <= np.ptp(X[0] @ side) * (1 + 1e-6) else across  # ties: front
    elif view == "auto":
        base = thin
    else:
        base = {"front": front, "back": -front, "side": thin if abs(thin @ side) > 0.7 else side}[view]
    turn = np.cross(up, base)
    turn = turn * (np.sign(turn @ front) or 1.0) if known else turn
    if view == "back":
        turn = -turn
    az, el = np.radians(_AZIMUTH), np.radians(_ELEVATION)
    return up, np.cos(el) * (np.cos(az) * base + np.sin(az) * turn) + np.sin(el) * up


def parse_view(text: str):
    """``--view``'s value: a name of :data:`VIEWS` or ``X,Y,Z`` as a ``(3,)`` float64."""
    if text in VIEWS:
        return text
    try:
        d = np.array([float(v) for v in text.split(",")])
    except ValueError:
        d = np.zeros(0)
    if d.shape != (3,) or not np.all(np.isfinite(d)) or not np.linalg.norm(d) > 0:
        raise InputError(f"--view: expected one of {', '.join(VIEWS)} or a direction X,Y,Z, got {text!r}")
    return d


def _orientation(frames, view_dir, up):
    """Unit ``forward``, ``right`` and screen-up vectors; defaults from :func:`view_axes`.

    ``view_dir`` may be a name of :data:`VIEWS`; from straight above, screen-up is the front.
    """
    auto = up is None
    if isinstance(view_dir, str) or view_dir is None or up is None:
        auto_up, auto_dir = view_axes(frames, "auto" if view_dir is None else view_dir)
        up = auto_up if up is None else up
        if view_dir is None or isinstance(view_dir, str):
            view_dir = auto_dir
    if auto and abs(np.asarray(view_dir, dtype=np.float64) @ up) > 0.99 * np.linalg.norm(view_dir):
        up = np.cross(view_dir, np.eye(3)[int(np.argmin(np.abs(view_dir)))])  # from above: any screen-up
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    f = np.asarray(view_dir, dtype=np.float64)
    f = f / np.linalg.norm(f)
    right = np.cross(up, f)
    if np.linalg.norm(right) < 1e-9:
        raise InputError(f"camera: view_dir {tuple(f)} is parallel to up {tuple(up)}")
    right /= np.linalg.norm(right)
    return f, right, np.cross(f, right)


def _screen_box(X, f, right, true_up):
    """Centre (3,) of the screen-space box of points ``X (k, 3)``, its half extents, its depth span."""
    px, py, pz = X @ right, X @ true_up, X @ f
    cx, cy, cz = 0.5 * (px.min() + px.max()), 0.5 * (py.min() + py.max()), 0.5 * (pz.min() + pz.max())
    center = right * cx + true_up * cy + f * cz
    return center, 0.5 * np.ptp(px), 0.5 * np.ptp(py), float(np.ptp(pz))


def _fit_aspect(hw, hh, aspect, margin):
    scale = 1.0 / (1.0 - 2.0 * margin)
    hw, hh = max(hw, 1e-9) * scale, max(hh, 1e-9) * scale
    return (hh * aspect, hh) if hw / hh < aspect else (hw, hw / aspect)


def frame_camera(frames, aspect: float = 1.0, view_dir=None, up=None, margin: float = 0.04) -> Camera:
    """One orthographic camera that frames every vertex of every frame.

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose.
    aspect : float
        Width / height of the image.
    view_dir : (3,) float64, optional
        Direction from the scene to the camera. Default: :func:`view_axes` (the reference pose
        from its side).
    up : (3,) float64, optional
        Default: :func:`view_axes`.
    margin : float
        Empty border, as a fraction of the image size on each side.
    """
    X = np.asarray(frames, dtype=np.float64)
    f, right, true_up = _orientation(X, view_dir, up)
    # The exact screen extent of all points (not just box corners) keeps the framing tight.
    center, hw, hh, span = _screen_box(X.reshape(-1, 3), f, right, true_up)
    hw, hh = _fit_aspect(hw, hh, aspect, margin)
    depth = 2.0 * span + 2.0 * max(hw, hh)
    return Camera(center=center, forward=f, up=true_up, half_width=float(hw), half_height=float(hh), depth=depth)


def tile_cameras(frames, indices, aspect: float = 1.0, view_dir=None, up=None, margin: float = 0.04) -> list[Camera]:
    """One camera per tile: the same direction and scale, each centred on its own frame.

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose.
    indices : sequence of int
        The frames shown.
    aspect, view_dir, up, margin
        As in :func:`frame_camera`.

    Returns
    -------
    list of Camera
        ``len(indices)`` cameras whose visible rectangle is the largest screen extent of any
        shown frame: a figure that travels far keeps its size, and sizes compare across tiles.
    """
    X = np.asarray(frames, dtype=np.float64)
    f, right, true_up = _orientation(X, view_dir, up)
    boxes = [_screen_box(X[t], f, right, true_up) for t in indices]
    hw, hh = _fit_aspect(max(b[1] for b in boxes), max(b[2] for b in boxes), aspect, margin)
    depth = 2.0 * max(b[3] for b in boxes) + 2.0 * max(hw, hh)
    return [Camera(center=c, forward=f, up=true_up, half_width=float(hw), half_height=float(hh), depth=depth)
            for c, _, _, _ in boxes]
