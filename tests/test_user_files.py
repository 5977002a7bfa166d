"""Issue 24's reproductions on result folders and batch: a file nearrigid did not write is never lost.

Each test runs the command line as a user would (a child process, as in test_fault_injection.py)
and checks the one-line refusal, the exit status of its error class (2 bad input, 3 environment)
and that every file of the user is still there, byte for byte. A full disk, a mount point and a
read-only folder are real: a small tmpfs mounted in a private mount namespace (``unshare -m``).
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

from nearrigid.testing.synthetic import articulated_animation
from pipeline.io.atomic import replace_dir
from pipeline.io.outdir import MARKER
from pipeline.io.outputs import load_results

CLI = [sys.executable, "-m", "pipeline.cli"]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]),
                                                    os.environ.get("PYTHONPATH", "")])}


def _run(args, cwd, timeout=180):
    return subprocess.run([*CLI, *map(str, args)], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=ENV)


def _in_tmpfs(mount: Path, size: str, script: str, cwd, ro_after: str = ""):
    """Run shell ``script`` with a fresh tmpfs of ``size`` at ``mount`` (private mount namespace)."""
    mount.mkdir(parents=True, exist_ok=True)
    cli = " ".join([sys.executable, "-m", "pipeline.cli"])
    body = f"mount -t tmpfs -o size={size} tmpfs {mount} && {ro_after} {script.replace('NR', cli)}"
    return subprocess.run(["unshare", "-m", "sh", "-c", body], cwd=cwd, capture_output=True, text=True,
                          timeout=240, env=ENV)


def _error_line(proc) -> str:
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    return lines[0]


def _tree(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture()
def work(tmp_path):
    anim = articulated_animation("two_bone", n_frames=4, target_faces=400)
    np.savez(tmp_path / "ok.npz", frames=anim.frames, faces=anim.faces)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    np.savez(tmp_path / "a" / "x.npz", frames=anim.frames, faces=anim.faces)
    np.savez(tmp_path / "b" / "x.npz", frames=anim.frames * 1.5, faces=anim.faces)
    return tmp_path


def test_1_batch_never_replaces_a_folder_with_a_foreign_report(work):
    """1. A user's folder holding a report.json (no marker) is refused in one line, thesis.tex kept."""
    item = work / "O" / "ok"
    item.mkdir(parents=True)
    (item / "report.json").write_text("{}")
    (item / "thesis.tex").write_text("precious")
    proc = _run(["batch", "ok.npz", "-o", "O", "-j", "0", "-q"], work)
    assert proc.returncode == 2
    assert _error_line(proc) == (f"nearrigid: error: ok: O/ok: has a report.json but no nearrigid marker ({MARKER}): "
                                 "results of an older nearrigid, or not nearrigid's; nearrigid will not delete it: "
                                 "move it away or choose another output folder")
    assert _tree(item) == {"report.json": b"{}", "thesis.tex": b"precious"}
    # Real results of this very item with a file added: refused naming the file, kept.
    shutil.rmtree(item)
    assert _run(["batch", "ok.npz", "-o", "O", "-j", "0", "-q"], work).returncode == 0
    (item / "thesis.tex").write_text("precious")
    proc = _run(["batch", "ok.npz", "-o", "O", "-j", "0", "-q", "--force"], work)
    assert proc.returncode == 2 and "holds files nearrigid did not write (thesis.tex)" in _error_line(proc)
    assert (item / "thesis.tex").read_text() == "precious" and load_results(item).n_parts >= 1


@pytest.mark.parametrize("command", ["segment", "transfer"])
def test_2_force_replaces_only_what_nearrigid_wrote(work, command):
    """2. --force refuses a result folder with a user's notes and renders, and one without the marker."""
    base = ["segment", "ok.npz", "-o", "R", "-q"] if command == "segment" else \
        ["transfer", "ok.npz", "--target", "target.obj", "-o", "R", "-q", "--plain"]
    if command == "transfer":
        from pipeline.io.writers import write_obj

        z = np.load(work / "ok.npz")
        write_obj(work / "target.obj", z["frames"][0] * 1.2, z["faces"])
    assert _run(base, work).returncode == 0
    out = work / "R"
    report = json.loads((out / "report.json").read_text())
    listed = set(report["outputs"]["files"])
    assert listed | {MARKER} == {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
    assert all((out / f).stat().st_size == n for f, n in report["outputs"]["sizes"].items())
    (out / "notes.txt").write_text("mine")
    (out / "renders").mkdir()
    (out / "renders" / "a.png").write_bytes(b"png")
    before = _tree(out)
    proc = _run([*base, "--force"], work)
    assert proc.returncode == 2, proc.stderr
    assert _error_line(proc) == ("nearrigid: error: R: holds files nearrigid did not write (notes.txt, renders/); "
                                 "nothing was deleted: move them out of the folder, or choose another output folder")
    assert _tree(out) == before
    # A listed file edited since: refused too.
    (out / "notes.txt").unlink()
    shutil.rmtree(out / "renders")
    with open(out / "report.json", "a") as f:
        f.write(" ")
    proc = _run([*base, "--force"], work)
    assert proc.returncode == 2 and f"its {MARKER} does not match its report.json" in _error_line(proc)
    # Older results (no marker): refused with the remedy.
    (out / MARKER).unlink()
    proc = _run([*base, "--force"], work)
    assert proc.returncode == 2 and "no nearrigid marker" in _error_line(proc) and "move it away" in proc.stderr
    shutil.rmtree(out)
    assert _run(base, work).returncode == 0 and _run([*base, "--force"], work).returncode == 0


def test_3_two_inputs_of_one_name_never_share_a_result_folder(work):
    """3. a/x.npz then b/x.npz into one OUTROOT: the second is refused naming both; together they get two names."""
    assert _run(["batch", "a/x.npz", "-o", "O", "-j", "0", "-q"], work).returncode == 0
    first = _tree(work / "O" / "x")
    proc = _run(["batch", "b/x.npz", "-o", "O", "-j", "0", "-q"], work)
    assert proc.returncode == 2
    line = _error_line(proc)
    assert f"holds the results of {work / 'a' / 'x.npz'}, not of {work / 'b' / 'x.npz'}" in line
    assert _tree(work / "O" / "x") == first
    proc = _run(["batch", "a/x.npz", "b/x.npz", "-o", "P", "-j", "0", "-q"], work)
    assert proc.returncode == 0, proc.stderr
    assert {p.name for p in (work / "P").iterdir() if p.is_dir()} == {"a__x", "b__x"}
    np.testing.assert_allclose(load_results(work / "P" / "b__x").reference,
                               np.load(work / "b" / "x.npz")["frames"][0], rtol=0, atol=1e-5)


def test_9_outdir_checked_before_computing(work):
    """9. Read-only, mount point, the current folder or a parent, an input's folder: refused first.

    ``--parts 200`` passes the argument check and fails only after reading (at most 15 parts on
    this 240-face mesh), so a refusal naming OUTDIR proves the check came before the input was read."""
    late = ["--parts", "200", "-q"]
    proc = _in_tmpfs(work / "ro", "1m", f"mkdir {work}/ro/out && mount -o remount,ro {work}/ro && "
                                        f"NR segment ok.npz -o ro/out {' '.join(late)}", work)
    assert proc.returncode == 3, proc.stderr
    assert _error_line(proc) == (f"nearrigid: error: {work}/ro: is not writable (nearrigid builds the results "
                                 "beside OUTDIR and swaps them in); choose another output folder")
    proc = _in_tmpfs(work / "mnt", "1m", f"NR segment ok.npz -o mnt {' '.join(late)}; echo rc=$?; ls -A mnt", work)
    assert "rc=2" in proc.stdout and proc.stdout.strip().endswith("rc=2"), proc.stdout  # still empty
    assert "nearrigid: error: mnt: is a mount point, which cannot be replaced by a rename" in proc.stderr
    shell = work / "deep" / "shell"
    shell.mkdir(parents=True)
    (shell / "keep.txt").write_text("mine")
    for outdir in (".", ".."):
        proc = _run(["segment", work / "ok.npz", "-o", outdir, *late], shell)
        assert proc.returncode == 2 and "is the current folder or contains it" in _error_line(proc), proc.stderr
    assert _tree(work / "deep") == {"shell/keep.txt": b"mine"}
    proc = _run(["segment", "a/x.npz", "-o", "a", *late], work)
    assert proc.returncode == 2 and "a: contains the input a/x.npz" in _error_line(proc)


def test_9_a_precreated_outdir_keeps_its_mode_and_owner(work):
    out = work / "shared"
    out.mkdir()
    os.chmod(out, 0o2751)
    os.chown(out, 65534, 65534)
    assert _run(["segment", "ok.npz", "-o", "shared", "-q"], work).returncode == 0
    st = out.stat()
    assert (oct(st.st_mode & 0o7777), st.st_uid, st.st_gid) == (oct(0o2751), 65534, 65534)
    assert _run(["segment", "ok.npz", "-o", "shared", "-q", "--force", "--delta", "0.3"], work).returncode == 0
    st = out.stat()
    assert (oct(st.st_mode & 0o7777), st.st_uid, st.st_gid) == (oct(0o2751), 65534, 65534)
    assert load_results(out).report["parameters"]["segment"]["delta"] == 0.3


def test_11_a_full_disk_is_the_environment_named_by_path(work):
    """11. A full disk: exit 3 naming the file, no half-written folder; batch-summary.json keeps no
    earlier run's statuses; --dry-run exits 2 naming the item that would fail."""
    proc = _in_tmpfs(work / "disk", "8k", "NR segment ok.npz -o disk/out -q; echo rc=$?; ls -A disk", work)
    assert proc.stdout.strip() == "rc=3", proc.stdout
    assert proc.stderr.startswith(f"nearrigid: error: {work}/disk/out/") and "No space left on device" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    script = ("NR batch ok.npz -o disk/O -j 0 -q; echo rc=$?; "
              "head -c 8m /dev/zero > disk/fill 2>/dev/null; "
              "NR batch ok.npz -o disk/O -j 0 -q --force --delta 0.3; echo rc=$?; ls -A disk/O; "
              "cat disk/O/ok/report.json")
    proc = _in_tmpfs(work / "disk", "2m", script, work)
    lines = proc.stdout.splitlines()
    assert lines[:2] == ["rc=0", "rc=3"], (proc.stdout, proc.stderr)
    assert lines[2:4] == [".nearrigid-batch.lock", "ok"], proc.stdout  # the earlier summary is gone, the results old
    assert json.loads("\n".join(lines[4:]))["parameters"]["segment"]["delta"] == 0.15
    assert "batch-summary.json: No space left on device" in proc.stderr, proc.stderr
    assert _run(["batch", "ok.npz", "a/x.npz", "-o", "D", "--dry-run"], work).returncode == 0
    assert not (work / "D").exists()
    (work / "D" / "x").mkdir(parents=True)
    (work / "D" / "x" / "mine.txt").write_text("mine")
    proc = _run(["batch", "ok.npz", "a/x.npz", "-o", "D", "--dry-run"], work)
    assert proc.returncode == 2 and _error_line(proc).startswith("nearrigid: error: x: D/x: is not empty and has no")
    assert proc.stdout.splitlines()[1].split()[:3] == ["x", "fail:", "D/x:"] and "ok  run (new)" in proc.stdout


def test_12_one_batch_at_a_time_on_an_outroot(work):
    """12. A second batch on a busy OUTROOT refuses in one line (exit 3), or waits with --wait."""
    (work / "O").mkdir()
    holder = subprocess.Popen([sys.executable, "-c", "import sys\nfrom pipeline.batch.lock import outroot_lock\n"
                               "with outroot_lock(sys.argv[1]):\n    print('held', flush=True)\n    sys.stdin.readline()\n",
                               str(work / "O")], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=ENV)
    waiting = None
    try:
        assert holder.stdout.readline().strip() == "held"
        proc = _run(["batch", "ok.npz", "-o", "O", "-j", "0", "-q"], work)
        assert proc.returncode == 3
        assert _error_line(proc) == (f"nearrigid: error: O: another nearrigid batch (pid {holder.pid}) is writing into "
                                     "this folder; wait for it to end, or run with --wait")
        assert not (work / "O" / "ok").exists()
        waiting = subprocess.Popen([*CLI, "batch", "ok.npz", "-o", "O", "-j", "0", "--wait"], cwd=work, env=ENV,
                                   stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
        assert waiting.stderr.readline().strip() == f"nearrigid: O: waiting for the batch (pid {holder.pid}) writing here"
        assert not (work / "O" / "ok").exists()
        holder.stdin.close()  # the first batch ends
        assert waiting.wait(timeout=180) == 0, waiting.stderr.read()
    finally:
        for p in (holder, waiting):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    summary = json.loads((work / "O" / "batch-summary.json").read_text())
    report = json.loads((work / "O" / "ok" / "report.json").read_text())
    assert report["batch"]["run_id"] == summary["run_id"] and summary["items"][0]["status"] == "done"


def test_a_file_added_during_the_swap_is_kept(tmp_path):
    """The old folder is emptied of the listed files only; anything else is kept beside it."""
    old, new = tmp_path / "out", tmp_path / "new"
    old.mkdir()
    new.mkdir()
    (old / "labels.npy").write_bytes(b"old")
    (old / "late.txt").write_text("mine")
    (new / "labels.npy").write_bytes(b"new")
    replace_dir(new, old, owned=["labels.npy"])
    assert _tree(old) == {"labels.npy": b"new"}
    kept = [p for p in tmp_path.iterdir() if p.name.startswith("out.kept-")]
    assert len(kept) == 1 and _tree(kept[0]) == {"late.txt": b"mine"}
