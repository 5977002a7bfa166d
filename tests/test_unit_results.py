"""Issue 24, part B: one unit per result, inputs checked, bounds (reproductions 4, 5, 7, 8, 10).

Each test runs the command line in a child process as a user would (the style of
tests/test_fault_injection.py): kills and full disks are injected with strace
(``-e inject=SYSCALL:signal=SIGKILL`` / ``:error=ENOSPC``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from test_fault_injection import small  # noqa: F401 (the fixture: a.npz and target.obj)

CLI = [sys.executable, "-m", "pipeline.cli"]
STRACE = shutil.which("strace") or "/usr/bin/strace"


def _run(args, cwd, strace=(), timeout=120):
    return subprocess.run([*strace, *CLI, *map(str, args)], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def _one_error_line(proc, *names) -> str:
    """The run failed with exit 2 and one line on stderr naming each of ``names``."""
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("nearrigid: error: "), proc.stderr
    for name in names:
        assert str(name) in lines[0], (name, lines[0])
    return lines[0]




@pytest.fixture()
def segmented(small):
    assert _run(["segment", "a.npz", "-o", "out", "-q"], small).returncode == 0
    return small


# ------------------------------------------------------------------ 8, 10: bounds and regular files


@pytest.mark.parametrize("fps", ["1e308", "1e-300", "0", "-5", "1000.5"])
def test_8_fps_out_of_range_is_refused_everywhere_before_any_work(segmented, fps):
    d = segmented
    runs = {
        "export": ["export", "out", "-o", "x.glb", "--fps", fps],
        "segment --export": ["segment", "a.npz", "-o", "s", "--export", "glb", "--fps", fps],
        "batch --export": ["batch", "a.npz", "-o", "b", "--export", "glb", "--fps", fps, "-j", "0"],
        "transfer --cache": ["transfer", "a.npz", "--target", "target.obj", "-o", "t", "--plain",
                             "--cache", "t.usdc", "--fps", fps],
        "view": ["view", "out", "--fps", fps, "--screenshot", "v.png"],
    }
    for what, args in runs.items():
        before = set(os.listdir(d))
        _one_error_line(_run([*args, "-q"], d), "--fps", "1000")
        assert set(os.listdir(d)) == before, what  # nothing written, not even a folder


def test_8_fps_at_the_bounds_is_written_as_asked(segmented):
    from pipeline.io.gltf import read_glb

    for fps in (1000.0, 0.001):
        assert _run(["export", "out", "-o", "x.glb", "--fps", fps, "-q"], segmented).returncode == 0
        times = read_glb(segmented / "x.glb").times
        assert np.all(np.isfinite(times))
        np.testing.assert_allclose(np.diff(times), 1.0 / fps, rtol=1e-6)


def test_10_parts_above_the_stated_maximum_is_refused_before_the_search(small):
    from nearrigid.constants import MAX_PARTS, MIN_FACES_PER_PART

    faces = len(np.load(small / "a.npz")["faces"])
    top = min(MAX_PARTS, faces // MIN_FACES_PER_PART)
    line = _one_error_line(_run(["segment", "a.npz", "-o", "o", "-q", "--parts", top + 1], small), "--parts")
    assert f"at most {top}" in line
    _one_error_line(_run(["segment", "a.npz", "-o", "o", "-q", "--parts", 1000], small), "--parts", MAX_PARTS)
    _one_error_line(_run(["batch", "a.npz", "-o", "b", "-q", "-j", "0", "--parts", 1000], small), "parts", MAX_PARTS)
    assert not (small / "o").exists()


@pytest.mark.parametrize("kind", ["fifo", "device", "folder"])
def test_10_inputs_must_be_regular_files_no_hang(small, kind):
    d = small
    if kind == "fifo":
        os.mkfifo(d / "in.npz")
        os.mkfifo(d / "in.obj")
        os.mkfifo(d / "names.json")
        npz, obj, js = d / "in.npz", d / "in.obj", d / "names.json"
    elif kind == "device":
        npz = obj = js = Path("/dev/zero")
    else:
        for n in ("in.npz", "in.obj", "names.json"):
            (d / n).mkdir()
        npz, obj, js = d / "in.npz", d / "in.obj", d / "names.json"
    assert _run(["segment", "a.npz", "-o", "out", "-q"], d).returncode == 0
    runs = [["segment", npz, "-o", "o1"], ["info", obj],
            ["transfer", "a.npz", "--target", obj, "-o", "o2", "--plain"],
            ["transfer", "a.npz", "--target", "target.obj", "-o", "o3", "--markers", obj],
            ["export", "out", "-o", "x.glb", "--joint-names", js],
            ["view", "a.npz", "--labels", npz, "--screenshot", "v.png"],
            ["render", "out", "-o", "r.png", "--input", npz]]
    if kind != "folder":  # a folder is a folder input for segment / info: its own message
        runs.append(["segment", "a.npz", "-o", "o4", "--reference", obj])
    for args in runs:
        proc = _run([*args, "-q"], d, timeout=60)  # a FIFO opened would block: the timeout fails the test
        assert proc.returncode == 2, (args, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr, (args, proc.stderr)


# ------------------------------------------------------------------ 5: the sheet is part of the unit


def _listing(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_5_segment_render_draws_the_sheet_before_the_swap(segmented, monkeypatch, capsys):
    """A full disk while drawing sheet.png: exit 2 naming the file, the old result byte for byte,
    nothing new swapped in, no temporary left; without the fault the sheet lands with the result."""
    import errno

    from pipeline.cli import main
    from pipeline.qa import render

    d = segmented
    monkeypatch.chdir(d)
    old = _listing(d / "out")

    def full_disk(path, image):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(render, "write_png", full_disk)
    code = main(["segment", "a.npz", "-o", "out", "--force", "--render", "-q", "--delta", "0.3"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "sheet.png" in err[0] and "No space left" in err[0], err
    assert _listing(d / "out") == old
    assert sorted(os.listdir(d)) == sorted(["a.npz", "target.obj", "out"]), os.listdir(d)
    monkeypatch.undo()
    monkeypatch.chdir(d)
    assert main(["segment", "a.npz", "-o", "out", "--force", "--render", "-q", "--delta", "0.3"]) == 0
    report = json.loads((d / "out" / "report.json").read_text())
    assert "sheet.png" in report["outputs"]["files"] and (d / "out" / "sheet.png").is_file()
    assert report["parameters"]["segment"]["delta"] == 0.3
