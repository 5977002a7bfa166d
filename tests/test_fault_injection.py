"""Kill every writing command at every rename / unlink / rmdir it makes; the results survive.

strace's fault injection (``-e inject=SYSCALL:signal=SIGKILL:when=K``) kills the command as it
enters its K-th call of SYSCALL, for every K the command makes (counted in a first, traced run:
strace counts per system call and per process, so the points are taken one system call at a
time). Before each kill ``OUTDIR`` holds a previous run's complete results, made with other
parameters so old and new can be told apart. After each kill ``OUTDIR`` must hold complete
results, old or new; the next (unkilled) run must succeed and leave no ``NAME.tmp-*`` /
``NAME.old-*`` sibling behind.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from nearrigid.testing.synthetic import articulated_animation
from pipeline.io.outputs import load_results
from pipeline.io.readers import read_animation
from pipeline.io.writers import write_obj

SYSCALLS = ("rename", "renameat", "renameat2", "unlink", "unlinkat", "rmdir")
STRACE = shutil.which("strace") or "/usr/bin/strace"  # scripts/_env.sh installs it
CLI = [sys.executable, "-m", "pipeline.cli"]
_CALL = re.compile(r"^(\d+)\s+(\w+)\(")  # strace -f -o FILE: "PID call(args) = ret"


def _run(args, cwd, strace=()):
    return subprocess.run([*strace, *CLI, *map(str, args)], cwd=cwd, capture_output=True, text=True, timeout=120)


def _kill_points(args, cwd, scratch: Path) -> Counter:
    """How often the command's main process calls each system call of SYSCALLS."""
    log = scratch / "trace.txt"
    proc = _run(args, cwd, [STRACE, "-f", "-qq", "-o", str(log), "-e", "trace=" + ",".join(SYSCALLS)])
    assert proc.returncode == 0, proc.stderr
    counts: Counter = Counter()
    main_pid = None
    for line in log.read_text().splitlines():
        m = _CALL.match(line)
        if not m:
            continue
        pid = m.group(1)
        main_pid = main_pid or pid
        if pid == main_pid and m.group(2) in SYSCALLS:
            counts[m.group(2)] += 1
    return counts


def _strays(folder: Path, name: str) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if re.fullmatch(rf"{re.escape(name)}\.(tmp|old)-\d+-[0-9a-f]+", p.name))


def _inject_everywhere(args, cwd, outdirs, snapshot, restore, check, expected_points: int,
                       allowed=("old", "new")):
    """Kill ``args`` at each point; after each kill ``check()`` (one of ``allowed``); then rerun
    and check no strays."""
    counts = _kill_points(args, cwd, cwd)
    assert sum(counts.values()) >= expected_points, counts
    kills = 0
    for call, n in sorted(counts.items()):
        for k in range(1, n + 1):
            restore(snapshot)
            before = {out.parent: set(os.listdir(out.parent)) for out in outdirs}
            proc = _run(args, cwd, [STRACE, "-f", "-qq", "-o", "/dev/null",
                                    "-e", f"trace={call}", "-e", f"inject={call}:signal=SIGKILL:when={k}"])
            assert proc.returncode in (-signal.SIGKILL, 128 + signal.SIGKILL), (call, k, proc.returncode, proc.stderr)
            kills += 1
            what = check()
            assert what in allowed, (call, k, what)
            again = _run(args, cwd)
            assert again.returncode == 0, (call, k, again.stderr)
            assert check() == "new", (call, k)
            for out in outdirs:
                assert _strays(out.parent, out.name) == [], (call, k)
                # Nor any temporary of another naming: the folder holds what it held, and the result.
                assert set(os.listdir(out.parent)) == before[out.parent] | {out.name}, (call, k)
            # Whatever the kill left behind was cleaned up and said in one line.
            if "siblings behind" in again.stderr:
                assert len([ln for ln in again.stderr.splitlines() if "siblings behind" in ln]) <= len(outdirs)
    return kills


def _snapshotter(root: Path, names):
    def snapshot():
        keep = root / "_pristine"
        shutil.rmtree(keep, ignore_errors=True)
        keep.mkdir()
        for n in names:
            if (root / n).is_dir():
                shutil.copytree(root / n, keep / n)
            else:
                shutil.copy2(root / n, keep / n)
        return keep

    def restore(keep):
        for n in names:
            p = root / n
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
            if (keep / n).is_dir():
                shutil.copytree(keep / n, p)
            else:
                shutil.copy2(keep / n, p)
        for p in root.iterdir():  # strays of the previous kill's rerun never survive; these are fresh
            assert not re.search(r"\.(tmp|old)-\d+-", p.name), p

    return snapshot, restore


@pytest.fixture()
def small(tmp_path):
    anim = articulated_animation("two_bone", n_frames=4, target_faces=400)
    np.savez(tmp_path / "a.npz", frames=anim.frames, faces=anim.faces)
    write_obj(tmp_path / "target.obj", anim.frames[0] * np.array([1.0, 1.3, 1.3]), anim.faces)
    return tmp_path


def _delta_of(report: dict) -> float:
    return report["parameters"]["segment"]["delta"]


def test_segment_force_killed_anywhere_keeps_complete_results(small):
    out = small / "out"
    assert _run(["segment", "a.npz", "-o", out, "-q", "--delta", "0.3"], small).returncode == 0
    snapshot, restore = _snapshotter(small, ["out"])
    keep = snapshot()

    def check():
        res = load_results(out)
        assert res.labels.shape == (len(res.faces),)
        return {0.3: "old", 0.15: "new"}.get(_delta_of(res.report), "neither")

    kills = _inject_everywhere(["segment", "a.npz", "-o", out, "-q", "--force"], small, [out], keep, restore,
                               check, expected_points=14)
    assert kills >= 14


def test_transfer_force_killed_anywhere_keeps_complete_results(small):
    out = small / "tout"
    base = ["transfer", "a.npz", "--target", "target.obj", "-o", out, "-q"]
    assert _run([*base, "--plain"], small).returncode == 0  # old results: no segmentation
    snapshot, restore = _snapshotter(small, ["tout"])
    keep = snapshot()

    def check():
        report = json.loads((out / "report.json").read_text())
        produced = read_animation(out / "transferred.npz")
        assert produced.frames.shape[0] == 4 and np.all(np.isfinite(produced.frames))
        if report["mode"] == "plain":
            assert not (out / "labels.npy").exists()
            return "old"
        labels = np.load(out / "labels.npy")
        assert labels.shape == (len(produced.faces),)
        assert (out / "parts.ply").is_file() and (out / "source_labels.npy").is_file()
        return "new"

    kills = _inject_everywhere([*base, "--force"], small, [out], keep, restore, check, expected_points=10)
    assert kills >= 10


def test_batch_over_a_previous_batch_killed_anywhere_keeps_complete_results(small):
    root = small / "root"
    base = ["batch", "a.npz", "-o", root, "-j", "0", "-q"]
    # An earlier batch with other parameters; the new one recomputes the item.
    assert _run([*base, "--delta", "0.3"], small).returncode == 0
    snapshot, restore = _snapshotter(small, ["root"])
    keep = snapshot()

    def check():
        res = load_results(root / "a")
        summary = json.loads((root / "batch-summary.json").read_text())
        assert [it["name"] for it in summary["items"]] == ["a"]
        return {0.3: "old", 0.15: "new"}.get(_delta_of(res.report), "neither")

    kills = _inject_everywhere([*base, "--force"], small, [root / "a", root / "batch-summary.json"], keep, restore,
                               check, expected_points=15)
    assert kills >= 15


def test_render_killed_anywhere_keeps_a_complete_sheet(small):
    from pipeline.qa.image_io import read_png

    assert _run(["segment", "a.npz", "-o", "out", "-q"], small).returncode == 0
    sheet = small / "sheet.png"
    base = ["render", "out", "-o", sheet, "-q", "--tile", "48", "32"]
    assert _run([*base, "--columns", "3"], small).returncode == 0  # old sheet: 3 columns
    snapshot, restore = _snapshotter(small, ["sheet.png"])
    keep = snapshot()

    def check():
        width = read_png(sheet).shape[1]  # a cut-off PNG does not read
        return {3 * 48: "old", 2 * 48: "new"}.get(width, "neither")

    kills = _inject_everywhere([*base, "--columns", "2"], small, [sheet], keep, restore, check, expected_points=1)
    assert kills >= 1


def test_export_killed_anywhere_keeps_a_complete_file_and_report(small):
    """The ``.glb`` and its report land in three renames (pipeline.io.provenance): after a kill
    the file is one run's complete file and the report either describes it (its sha256) or is a
    landing record naming it; the rerun leaves both new."""
    from pipeline.io.gltf import read_glb
    from pipeline.io.provenance import file_sha256

    assert _run(["segment", "a.npz", "-o", "out", "-q"], small).returncode == 0
    glb, report = small / "a.glb", small / "a.glb.export.json"
    base = ["export", "out", "-o", glb, "-q"]
    assert _run([*base, "--fps", "10"], small).returncode == 0
    snapshot, restore = _snapshotter(small, ["a.glb", "a.glb.export.json"])
    keep = snapshot()
    state = {10.0: "old", 20.0: "new"}

    def check():
        # A cut-off .glb or JSON does not read; each must be one run's complete file.
        of_file = state.get(round(1.0 / float(np.diff(read_glb(glb).times).mean()), 6), "neither")
        rep = json.loads(report.read_text())
        if rep["state"] == "landing":  # the pair is being replaced: the file is one of the two it names
            assert file_sha256(glb) in (rep["replacing_sha256"], rep["landing_sha256"]), rep
            return "old" if of_file == "old" else "landing"
        assert rep["file_sha256"] == file_sha256(glb), "a report describing another file"
        assert state.get(rep["fps"]) == of_file, (of_file, rep["fps"])
        return of_file

    kills = _inject_everywhere([*base, "--fps", "20"], small, [glb, report], keep, restore, check, expected_points=3,
                               allowed=("old", "new", "landing"))
    assert kills >= 3
