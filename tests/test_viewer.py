"""The Open3D viewer: its state without a window, and a real window under Xvfb.

The window test starts its own Xvfb (``-displayfd`` picks a free display), drives the viewer in a
child process through the very callbacks the keys are bound to, captures the screen buffer after
each action, and checks the pictures here. The child keeps DISPLAY and GLFW out of this process.
"""

from __future__ import annotations

import os
import select
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from nearrigid.validate import InputError
from nearrigid.paper.dual_graph import dual_graph
from pipeline.qa.palette import heat_colors, part_colors
from pipeline.qa.viewer import KEY_HELP, KEYS, AnimationViewer, MeshView, NoDisplayError

REPO = Path(__file__).resolve().parents[1]


def test_state_without_a_window(two_bone, quadruped):
    X, F, L = two_bone.frames, two_bone.faces, two_bone.face_parts
    feats = np.array([3, 40])
    v = AnimationViewer(X, F, L, feature_faces=feats, coarse=(quadruped.frames[:4], quadruped.faces, quadruped.face_parts))
    expect_parts = part_colors(L, dual_graph(X[0], F).pairs)[L]
    np.testing.assert_array_equal(v.face_colors(), expect_parts)
    v.toggle_heat()
    np.testing.assert_allclose(v.face_colors(), heat_colors(v.mesh.face_heat), atol=0)
    v.toggle_features()
    c = v.face_colors()
    np.testing.assert_allclose(c[feats], 0.05)
    keep = np.setdiff1d(np.arange(len(F)), feats)
    np.testing.assert_allclose(c[keep], heat_colors(v.mesh.face_heat)[keep], atol=0)
    v.toggle_heat()
    v.toggle_features()
    np.testing.assert_array_equal(v.face_colors(), expect_parts)
    # Stepping wraps around both ways; vertices follow the frame.
    v.step(-1)
    assert v.frame == len(X) - 1
    np.testing.assert_array_equal(v.vertices(), X[-1])
    v.step(2)
    assert v.frame == 1
    # The coarse mesh takes the frame modulo its own length.
    v.toggle_coarse()
    assert v.mesh.name == "coarse" and len(v.mesh.faces) == len(quadruped.faces)
    v.step(4)
    np.testing.assert_array_equal(v.vertices(), quadruped.frames[5 % 4])
    v.toggle_coarse()
    assert v.mesh.name == "original"
    assert "frame" in v.status() and "parts" in v.status()
    with pytest.raises(RuntimeError, match="not open"):
        v.capture()


def test_frames_are_numbered_as_on_the_sheet_and_colours_stay_across_meshes(two_bone):
    X, F, L = two_bone.frames, two_bone.faces, two_bone.face_parts
    # The coarse mesh here: the same mesh with its two parts' numbers swapped.
    v = AnimationViewer(X, F, L, coarse=(X, F, 1 - L))
    assert v.status().startswith(f"frame 0/{len(X)}  original")
    v.step(-1)
    assert v.status().startswith(f"frame {len(X) - 1}/{len(X)}")  # the sheet's last column says frame T-1
    v.toggle_heat()
    assert "heat" in v.status()
    colors = v.meshes[0].colors
    v.toggle_heat()
    v.toggle_coarse()
    # Part k is the same colour on both meshes (the coarse one's own colouring would differ).
    np.testing.assert_array_equal(v.face_colors(), colors[1 - L])


def test_bad_inputs(two_bone):
    X, F, L = two_bone.frames, two_bone.faces, two_bone.face_parts
    with pytest.raises(InputError, match="coarse"):
        AnimationViewer(X, F, L, coarse=(X, F))
    with pytest.raises(InputError, match="feature_faces"):
        AnimationViewer(X, F, L, feature_faces=[len(F)])
    with pytest.raises(InputError, match="labels"):
        AnimationViewer(X, F, L[:-1])
    with pytest.raises(InputError, match="face_heat"):
        MeshView(X, F, L, face_heat=np.ones(2))
    with pytest.raises(InputError, match="fps"):
        AnimationViewer(X, F, L, fps=0)


def test_no_display_is_one_clear_error(two_bone, monkeypatch):
    # Open3D itself would fall back to an invisible EGL context and run() would never return.
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    v = AnimationViewer(two_bone.frames, two_bone.faces, two_bone.face_parts)
    with pytest.raises(NoDisplayError, match="DISPLAY"):
        v.open()
    assert v.vis is None


#: GLFW key codes (glfw3.h): printable keys are their upper-case ASCII code.
# GLFW key codes (glfw3.h); "?" is shift + GLFW_KEY_SLASH (47) on a US layout.
GLFW = {"space": 32, "right": 262, "left": 263, "esc": 256, "?": 47, **{c: ord(c.upper()) for c in "nphbfcqs"}}


def test_every_key_code_is_the_glfw_code_of_the_key_it_is_listed_as():
    for codes, names, method, _ in KEYS:
        assert sorted(codes) == sorted(GLFW[n] for n in names.split(" / ")), names
        assert callable(getattr(AnimationViewer, method))
    codes = [c for codes, *_ in KEYS for c in codes]
    assert len(codes) == len(set(codes))


def test_key_help_text_as_the_user_reads_it():
    lines = KEY_HELP.splitlines()
    assert lines[0] == "keys:"
    assert lines[1:] == ["  space      play / pause the animation",
                         "  n / right  next frame",
                         "  p / left   previous frame",
                         "  b          part boundaries as lines on / off",
                         "  h          deformation heat map (each face's largest D_ij) / part colours",
                         "  f          feature faces on / off",
                         "  c          coarse / original mesh (same part colours)",
                         "  s          save the window as nearrigid-frame-NNNN.png here",
                         "  ?          this key list on / off",
                         "  q / esc    close the window"]


# ----------------------------------------------------------------------------- real window


@pytest.fixture(scope="module")
def xvfb_display():
    assert shutil.which("Xvfb"), "Xvfb is needed for the viewer test (scripts/_env.sh installs it)"
    r, w = os.pipe()
    proc = subprocess.Popen(
        ["Xvfb", "-displayfd", str(w), "-screen", "0", "1024x768x24", "-nolisten", "tcp"],
        pass_fds=(w,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    os.close(w)
    try:
        ready, _, _ = select.select([r], [], [], 20)
        assert ready, "Xvfb did not report a display within 20 s"
        number = os.read(r, 32).decode().strip()
        assert number.isdigit(), f"Xvfb reported {number!r}"
        yield f":{number}"
    finally:
        os.close(r)
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


DRIVER = textwrap.dedent(
    """
    import sys
    import numpy as np
    from nearrigid.testing.synthetic import articulated_animation
    from pipeline.qa.viewer import AnimationViewer

    d = np.load("data/default.npz")
    X, F, L = d["frames"].astype(float), d["faces"].astype(np.int64), d["face_parts"].astype(np.int64)
    c = articulated_animation("quadruped", n_frames=6, target_faces=600)
    v = AnimationViewer(X, F, L, feature_faces=np.arange(0, len(F), 400),
                        coarse=(c.frames, c.faces, c.face_parts), size=(480, 360))
    v.open()
    press = lambda code: v.key_callbacks[code](v.vis)
    caps, frames = [v.capture()], [v.frame]
    press(ord("N")); caps.append(v.capture()); frames.append(v.frame)
    press(262); caps.append(v.capture()); frames.append(v.frame)          # right arrow
    press(ord("H")); caps.append(v.capture())                             # heat map
    press(ord("H")); press(ord("B")); caps.append(v.capture())            # parts + boundaries
    press(ord("C")); caps.append(v.capture()); coarse_faces = len(v.mesh.faces)
    press(ord("P")); frames.append(v.frame)
    part_rgb = v.meshes[0].part_rgb
    press(ord("Q"))
    np.savez(sys.argv[1], caps=np.stack(caps), frames=frames, coarse_faces=coarse_faces,
             closed=v.vis is None, part_colors=np.unique(part_rgb, axis=0))
    """
)


def test_window_steps_and_toggles_under_xvfb(xvfb_display, tmp_path):
    script = tmp_path / "drive.py"
    script.write_text(DRIVER)
    out = tmp_path / "caps.npz"
    runtime = tmp_path / "xdg"
    runtime.mkdir(mode=0o700)
    env = dict(os.environ, DISPLAY=xvfb_display, XDG_RUNTIME_DIR=str(runtime))
    res = subprocess.run([sys.executable, str(script), str(out)], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    assert KEY_HELP in res.stderr  # the keys are printed when the window opens
    r = np.load(out)
    caps = r["caps"]
    assert caps.shape == (6, 360, 480, 3) and caps.dtype == np.float32
    assert caps.min() >= 0 and caps.max() <= 1
    np.testing.assert_array_equal(r["frames"], [0, 1, 2, 1])
    assert bool(r["closed"])
    bg = np.all(caps > 0.999, axis=-1)
    for i, b in enumerate(bg):
        assert 0.03 < (~b).mean() < 0.9, (i, (~b).mean())  # a mesh, and not the whole window

    def changed(a, b):
        return np.any(np.abs(caps[a] - caps[b]) > 0.02, axis=-1).mean()

    # Each step moves the animation; two steps move it further than one.
    assert changed(0, 1) > 0.01 and changed(0, 2) > changed(0, 1) * 0.8 and changed(0, 2) > 0.02
    # The heat map recolours the same pose: same silhouette, other colours, white-to-blue.
    assert (bg[2] != bg[3]).mean() < 0.01
    assert changed(2, 3) > 0.5 * (~bg[2]).mean()
    heat_px = caps[3][~bg[3]]
    assert np.mean(heat_px[:, 2] >= heat_px[:, 0] - 0.01) > 0.97
    # Parts again (with boundary lines): mostly shaded part colours.
    px = caps[4][~bg[4]]
    ref = r["part_colors"]
    chroma = px / np.maximum(px.sum(axis=1, keepdims=True), 1e-9)
    refc = ref / ref.sum(axis=1, keepdims=True)
    near = np.linalg.norm(chroma[:, None] - refc[None], axis=2).min(axis=1) < 0.03
    assert near.mean() > 0.85
    # The coarse mesh is another mesh.
    assert int(r["coarse_faces"]) < 1000 and changed(4, 5) > 0.02


def test_viewer_draws_in_the_unit_frame_at_any_scale(two_bone):
    X, F, L = two_bone.frames, two_bone.faces, two_bone.face_parts
    base = AnimationViewer(X, F, L)
    for s in (1e-200, 1e200):
        v = AnimationViewer(X * s, F, L)
        np.testing.assert_array_equal(v.vertices(), X[0] * s)  # the state stays in the input's units
        cam = v.camera  # Open3D (float32) gets unit coordinates: the same camera at every scale
        np.testing.assert_allclose(cam.center, base.camera.center, rtol=0, atol=1e-12)
        np.testing.assert_allclose([cam.half_width, cam.half_height], [base.camera.half_width, base.camera.half_height],
                                   rtol=1e-12)
        np.testing.assert_allclose(v.unit.to_unit(v.vertices()), base.unit.to_unit(base.vertices()), rtol=0, atol=1e-12)
        assert v._marker_radius == pytest.approx(base._marker_radius, rel=1e-12)
        np.testing.assert_allclose(v.mesh.heat_rgb, base.mesh.heat_rgb, rtol=0, atol=1e-9)


def test_view_screenshot_writes_the_frame_with_its_status_line_under_xvfb(xvfb_display, tmp_path):
    from nearrigid.testing.synthetic import articulated_animation

    from pipeline.qa.image_io import read_png

    anim = articulated_animation("quadruped", n_frames=6, target_faces=1500)
    np.savez(tmp_path / "anim.npz", frames=anim.frames, faces=anim.faces)
    assert subprocess.run([sys.executable, "-m", "pipeline.cli", "segment", str(tmp_path / "anim.npz"), "-o",
                           str(tmp_path / "out"), "--quiet"], cwd=REPO, timeout=300).returncode == 0
    runtime = tmp_path / "xdg"
    runtime.mkdir(mode=0o700)
    env = dict(os.environ, DISPLAY=xvfb_display, XDG_RUNTIME_DIR=str(runtime))
    shots = {}
    for frame in (0, 3):
        shot = tmp_path / f"shot{frame}.png"
        res = subprocess.run([sys.executable, "-m", "pipeline.cli", "view", str(tmp_path / "out"), "--screenshot",
                              str(shot), "--frame", str(frame)], cwd=REPO, env=env, capture_output=True, text=True,
                             timeout=120)
        assert res.returncode == 0, res.stderr[-3000:]
        shots[frame] = read_png(shot)
    img = shots[0]
    assert img.shape == (768, 1024, 3)
    fg = ~np.all(img > 250, axis=-1)
    assert 0.03 < fg.mean() < 0.9
    # The status line: dark letters in the top-left corner, and they change with the frame.
    corner = lambda im: np.all(im[:40, :400] < 60, axis=-1)  # noqa: E731
    assert corner(img).sum() > 150
    assert (corner(img) != corner(shots[3])).sum() > 10
    # A frame out of range is one line, exit 2.
    res = subprocess.run([sys.executable, "-m", "pipeline.cli", "view", str(tmp_path / "out"), "--screenshot",
                          str(tmp_path / "x.png"), "--frame", "6"], cwd=REPO, env=env, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 2 and "Traceback" not in res.stderr and "--frame" in res.stderr
    assert not (tmp_path / "x.png").exists()
