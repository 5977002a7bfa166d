"""pipeline.io.atomic: the one-step swap, the rename-aside fallback and recovery after a kill."""

from __future__ import annotations

import errno
import logging
import os
import subprocess
import sys

import pytest

from pipeline.io import atomic


def _folder(path, text):
    path.mkdir()
    (path / "report.json").write_text(text)
    return path


def _siblings(parent):
    return sorted(p.name for p in parent.iterdir() if ".tmp-" in p.name or ".old-" in p.name)


def test_exchange_swaps_two_folders_in_one_step(tmp_path):
    a, b = _folder(tmp_path / "a", "A"), _folder(tmp_path / "b", "B")
    ino_a = a.stat().st_ino
    assert atomic.rename2(a, b, atomic.RENAME_EXCHANGE)  # Linux, tmpfs / ext4: supported
    assert (b / "report.json").read_text() == "A" and (a / "report.json").read_text() == "B"
    assert b.stat().st_ino == ino_a
    with pytest.raises(OSError) as exc:
        atomic.rename2(a, b, atomic.RENAME_NOREPLACE)
    assert exc.value.errno == errno.EEXIST


def test_replace_dir_puts_the_new_folder_in_and_deletes_the_old(tmp_path):
    dest = _folder(tmp_path / "out", "old")
    new = _folder(atomic.sibling(dest, "tmp"), "new")
    ino = new.stat().st_ino
    atomic.replace_dir(new, dest)
    assert dest.stat().st_ino == ino and (dest / "report.json").read_text() == "new"
    assert _siblings(tmp_path) == []
    # Onto nothing: a plain rename.
    atomic.replace_dir(_folder(tmp_path / "x.tmp-1-ab", "x"), tmp_path / "x")
    assert (tmp_path / "x" / "report.json").read_text() == "x" and _siblings(tmp_path) == []


def test_fallback_without_exchange_renames_aside_and_rolls_back(tmp_path, monkeypatch):
    monkeypatch.setattr(atomic, "rename2", lambda src, dst, flags: False)
    dest = _folder(tmp_path / "out", "old")
    atomic.replace_dir(_folder(tmp_path / "out.tmp-1-aa", "new"), dest)
    assert (dest / "report.json").read_text() == "new" and _siblings(tmp_path) == []
    # The second rename fails: the old results are put back.
    real_rename = os.rename

    def failing(src, dst):
        if str(src).endswith("out.tmp-2-bb"):
            raise OSError(errno.EIO, "I/O error")
        real_rename(src, dst)

    monkeypatch.setattr(atomic.os, "rename", failing)
    with pytest.raises(OSError, match="I/O error"):
        atomic.replace_dir(_folder(tmp_path / "out.tmp-2-bb", "newer"), dest)
    assert (dest / "report.json").read_text() == "new"
    assert _siblings(tmp_path) == ["out.tmp-2-bb"]


def _dead_pid():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_recover_restores_results_moved_aside_by_a_killed_fallback_run(tmp_path, caplog):
    """The fallback's kill point between its two renames: no OUTDIR, the old one aside."""
    pid = _dead_pid()
    _folder(tmp_path / f"out.old-{pid}-0a0a0a0a", "old")
    _folder(tmp_path / f"out.tmp-{pid}-0b0b0b0b", "new, never published")
    (tmp_path / f"batch-summary.json.tmp-{pid}-0c0c0c0c").write_text("{")
    with caplog.at_level(logging.WARNING, logger="pipeline.io.atomic"):
        actions = atomic.recover(tmp_path / "out")
    assert (tmp_path / "out" / "report.json").read_text() == "old"
    assert len(actions) == 2 and _siblings(tmp_path) == [f"batch-summary.json.tmp-{pid}-0c0c0c0c"]
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and "restored" in lines[0] and "removed" in lines[0]
    atomic.recover(tmp_path / "batch-summary.json")
    assert _siblings(tmp_path) == []


def test_recover_leaves_a_live_writers_siblings_alone(tmp_path):
    dest = tmp_path / "out"
    with atomic.staging_dir(dest) as tmp:
        (tmp / "report.json").write_text("writing")
        with atomic.atomic_file(tmp_path / "f.json", "w") as f:
            f.write("{}")
            assert atomic.recover(dest) == [] and atomic.recover(tmp_path / "f.json") == []
            assert len(_siblings(tmp_path)) == 2
        atomic.replace_dir(tmp, dest)
    assert (dest / "report.json").read_text() == "writing" and (tmp_path / "f.json").read_text() == "{}"
    assert _siblings(tmp_path) == []


def test_staging_dir_removes_its_folder_when_the_block_fails(tmp_path):
    with pytest.raises(RuntimeError):
        with atomic.staging_dir(tmp_path / "out") as tmp:
            (tmp / "half").write_text("x")
            raise RuntimeError
    assert list(tmp_path.iterdir()) == []


def test_without_advisory_locks_the_pid_in_the_name_decides(tmp_path, monkeypatch):
    monkeypatch.setattr(atomic, "_try_lock", lambda fd: None)  # as on Windows
    dead = _folder(tmp_path / f"out.tmp-{_dead_pid()}-0d0d0d0d", "dead")
    live = _folder(tmp_path / f"out.tmp-{os.getpid()}-0e0e0e0e", "ours")
    atomic.recover(tmp_path / "out")
    assert not dead.exists() and live.exists()
