"""Progress bars of ``nearrigid segment`` on a terminal: every long stage of the default draws one; ``--quiet`` none."""

from __future__ import annotations

import io
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.io.writers import write_animation

ROOT = Path(__file__).resolve().parents[1]

#: The stages of the default run that take seconds on a 1M-face mesh, each with its own bar.
BAR_STAGES = ("reading frames", "simplifying", "fine deformation", "refining boundaries", "rigid fits",
              "writing results")


class Tty(io.StringIO):
    """A stderr that says it is a terminal."""

    def isatty(self):
        return True


@pytest.fixture(scope="module")
def anim_npz(tmp_path_factory) -> Path:
    from nearrigid.testing.synthetic import articulated_animation

    s = articulated_animation("quadruped", n_frames=8)  # 1956 faces: simplified to 1000 below
    return write_animation(tmp_path_factory.mktemp("npz") / "quadruped.npz", s.frames, s.faces, fmt="npz")[0]


def finished_bars(text: str) -> list[str]:
    """Labels of the bars drawn to their end (``\\rLABEL [####] n/n``)."""
    return [m.group(1) for m in re.finditer(r"\r([^\r\n\[]+?) \[#+\] (\d+)/\2\n", text)]


@pytest.mark.parametrize("quiet", [False, True])
def test_every_long_stage_draws_a_bar_on_a_terminal_and_none_when_quiet(anim_npz, tmp_path, monkeypatch, quiet):
    err = Tty()
    monkeypatch.setattr(sys, "stderr", err)
    code = main(["segment", str(anim_npz), "-o", str(tmp_path / "out"), "--target-faces", "1000"] + ["-q"] * quiet)
    assert code == 0
    text = err.getvalue()
    if quiet:
        assert "\r" not in text and "[" not in text, text
        return
    bars = finished_bars(text)
    for stage in BAR_STAGES:
        assert bars.count(stage) == 1, (stage, bars, text)
    # Drawn in place (a terminal): the refinement's bar starts before its first round ends.
    assert "\rrefining boundaries [" + "." * 30 + "] 0/3" in text


def test_bars_on_a_pseudo_terminal_in_a_real_process(anim_npz, tmp_path):
    """The command itself, its stderr a pseudo-terminal: the bars are there, redrawn with carriage returns."""
    import pty

    main_fd, child_fd = pty.openpty()
    chunks = []
    try:
        proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "segment", str(anim_npz), "-o", str(tmp_path / "out"),
                                 "--target-faces", "1000"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=child_fd,
                                env={**os.environ, "PYTHONPATH": str(ROOT)})
        os.close(child_fd)
        while True:  # read while it runs: a full pseudo-terminal buffer would block the child
            try:
                data = os.read(main_fd, 65536)
            except OSError:  # EIO: the child's end is closed and everything was read
                break
            if not data:
                break
            chunks.append(data)
        proc.wait(timeout=300)
    finally:
        os.close(main_fd)
    assert proc.returncode == 0
    text = b"".join(chunks).decode(errors="replace").replace("\r\n", "\n")  # the terminal's newline translation
    bars = finished_bars(text)
    for stage in BAR_STAGES:
        assert stage in bars, (stage, text)
