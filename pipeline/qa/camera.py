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


def view_axes(frames) -> tuple[np.ndarray, np.ndarray]:
    """The default ``up`` and ``view_dir`` of a sheet: the reference pose seen from its side.

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose.

    Returns
    -------
    up : (3,) float64
        ``+y`` or ``+z``: the normal of the plane the centroid travels in, when it spans one (a
        character walking a circle); else the axis the centroid does not travel along, when it
        travels along ``y`` or ``z``; else ``+y``, or ``+z`` when the reference pose is thinnest
        along ``y`` (ties included).
    view_dir : (3,) float64
        Direction from the scene to the camera: the horizontal axis along which the reference
        pose is thinnest (a horse or a person is seen from the side), turned 25 degrees about
        ``up`` and raised 15 degrees.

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
    up_axis = None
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
                up_axis = k
        elif spread[0] >= _LINE_EXTENT * size:
            k = int(np.argmax(np.abs(axes[0])))
            if k in (1, 2) and abs(axes[0, k]) >= cos_max:
                up_axis = 3 - k  # travelling along y: z is up, and the other way round
    if up_axis is None:
        up_axis = 2 if extent[1] <= min(extent[0], extent[2]) else 1
    up = np.eye(3)[up_axis]
    others = [k for k in range(3) if k != up_axis]
    base = np.eye(3)[min(others, key=lambda k: (extent[k], k))]
    side = np.cross(up, base)
    az, el = np.radians(_AZIMUTH), np.radians(_ELEVATION)
    view_dir = np.cos(el) * (np.cos(az) * base + np.sin(az) * side) + np.sin(el) * up
    return up, view_dir


def _orientation(frames, view_dir, up):
    """Unit ``forward``, ``right`` and screen-up vectors; defaults from :func:`view_axes`."""
    if view_dir is None or up is None:
        auto_up, auto_dir = view_axes(frames)
        up = auto_up if up is None else up
        if view_dir is None:
            view_dir = auto_dir
            if abs(auto_dir @ (np.asarray(up, dtype=np.float64) / np.linalg.norm(up))) > 0.99:
                view_dir = np.cross(up, np.eye(3)[int(np.argmin(np.abs(up)))])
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
