"""The sheet and viewer camera sees a figure from its front or side, never from behind."""

from __future__ import annotations

import numpy as np
import pytest

from nearrigid.testing.biped import walking_biped
from nearrigid.testing.synthetic import articulated_animation
from nearrigid.validate import InputError
from pipeline.qa.camera import facing, parse_view, tile_cameras, view_axes

Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # z -> y, y -> -z


@pytest.mark.parametrize("heading", [0.0, 30.0, 90.0, 210.0, 300.0])
@pytest.mark.parametrize("travel", [0.0, 1.2], ids=["in-place", "walking"])
@pytest.mark.parametrize("y_up", [False, True], ids=["z-up", "y-up"])
def test_a_walking_biped_is_drawn_from_its_front(heading, travel, y_up):
    anim = walking_biped(n_frames=10, target_faces=2500, travel=travel, heading_deg=heading)
    front = np.array([np.cos(np.radians(heading)), np.sin(np.radians(heading)), 0.0])
    X = anim.frames
    if y_up:
        X, front = X @ Y_UP.T, Y_UP @ front
    up, view_dir = view_axes(X)
    np.testing.assert_array_equal(up, [0, 1, 0] if y_up else [0, 0, 1])
    np.testing.assert_allclose(facing(X, up), front, atol=0.35)
    # A person is thinnest front to back: the camera is in front of it (three-quarter), not behind.
    assert view_dir @ front > 0.8, view_dir @ front
    cams = tile_cameras(X, [0, len(X) - 1], aspect=1.0)
    assert all(c.forward @ front > 0.8 for c in cams)
    # Named views: from behind only when asked for.
    assert view_axes(X, "back")[1] @ front < -0.8
    assert view_axes(X, "front")[1] @ front > 0.8
    assert abs(view_axes(X, "side")[1] @ front) < 0.5
    assert view_axes(X, "top")[1] @ up == pytest.approx(1.0)


@pytest.mark.parametrize("travel", [False, True])
def test_a_quadruped_is_drawn_from_its_side_turned_towards_its_head(travel):
    # The synthetic quadruped's head points +x (z up); with global motion it also walks +x.
    anim = articulated_animation("quadruped", n_frames=8, target_faces=1500, global_motion=travel)
    up, view_dir = view_axes(anim.frames)
    np.testing.assert_array_equal(up, [0, 0, 1])
    assert facing(anim.frames, up) @ [1.0, 0.0, 0.0] > 0.9
    assert abs(view_dir[1]) > 0.8  # from its side (it is thinnest across)
    assert view_dir[0] > 0.2  # turned towards the front, not the tail


def test_parse_view():
    assert parse_view("front") == "front"
    np.testing.assert_array_equal(parse_view("1,0,-2"), [1.0, 0.0, -2.0])
    for bad in ("diagonal", "1,2", "0,0,0", "nan,1,1"):
        with pytest.raises(InputError, match="--view"):
            parse_view(bad)
