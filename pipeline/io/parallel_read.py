"""Frame files parsed by forked processes at once, each writing its frames into one shared array.

Apart from :mod:`pipeline.io.readers` because it is process plumbing (pipes, ``fork``, ``os._exit``)
and knows nothing of file formats: the caller hands it ``read_frame(t)``. Linux only; elsewhere,
for small inputs, beside other threads or in a pool's worker :func:`_reader_processes` says 1 and
the caller reads the files itself.
"""

from __future__ import annotations

import logging
import os
import signal
import struct
import sys
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

log = logging.getLogger(__name__)


# Below these forking costs more than it saves (a few ms: the fork, the child's first touches of
# copy-on-write pages, the tail where one process waits for another's last file). Measured on 2
# cores, serial -> this process + 1 forked reader, medians: lion-poses 4 frames (3 MB) 20.5 ->
# 21.4 ms, 9 frames (7 MB) 35 -> 30 ms; horse-poses (10, 14 MB) 64 -> 51 ms; camel-poses (10,
# 36 MB) 174 -> 121 ms; horse-gallop (48, 35 MB) 341 -> 202 ms; subdivided to 270k faces (640 MB)
# 6-8 -> 3.2 s, to 1.08M faces (2.7 GB) 28 -> 18 s. The OBJ parser did ~130 MB/s then; since
# pipeline.io.decimal_floats it parses the numbers ~3.5x faster, and at load 1.3-1.5 horse-gallop
# read serially in 0.22 s wall / 0.22 s CPU against 0.26 / 0.25 s forked (medians of 5): the
# thresholds above have not been measured again on an idle machine.
_FORK_MIN_FILES = 4
_FORK_MIN_BYTES = 4 << 20
_FORK_MAX_PROCESSES = 8


def _can_fork() -> bool:
    return sys.platform.startswith("linux") and hasattr(os, "fork")


def _in_pool_worker() -> bool:
    """Whether this process is a ``multiprocessing`` / ``concurrent.futures`` worker (as in
    ``pipeline.batch``, whose jobs already use every CPU)."""
    mp = sys.modules.get("multiprocessing")  # never imported: not a worker
    return mp is not None and (mp.parent_process() is not None or mp.current_process().daemon)


def _usable_cpus() -> int:
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def _reader_processes(workers, frame_files: Sequence[Path]) -> int:
    """How many processes, this one included, parse ``frame_files`` (1: this one alone)."""
    if len(frame_files) < 2:
        return 1
    if workers is not None:
        n = max(1, int(workers))
        return min(n, len(frame_files)) if n > 1 and _can_fork() else 1
    if len(frame_files) < _FORK_MIN_FILES:
        return 1
    import threading

    # Forking while other threads run can copy a lock they hold; then read here.
    if threading.active_count() > 1 or threading.current_thread() is not threading.main_thread():
        return 1
    n = min(_usable_cpus(), _FORK_MAX_PROCESSES, len(frame_files))
    if n < 2 or not _can_fork() or _in_pool_worker():
        return 1
    size = 0
    for f in frame_files:
        try:
            size += f.stat().st_size
        except OSError:  # the reader says what is wrong with it
            pass
        if size >= _FORK_MIN_BYTES:
            return n
    return 1


def _shared_array(shape: tuple) -> np.ndarray:
    """A zeroed float64 array in anonymous shared memory, written by forked readers in place.

    Once the readers have exited nothing else maps it, so it behaves as any array (a process
    forked later shares it instead of copying it on write; nothing here writes to frames).
    """
    import mmap

    count = int(np.prod(shape))
    return np.frombuffer(mmap.mmap(-1, max(8 * count, 8)), dtype=np.float64, count=count).reshape(shape)


_INDEX = struct.Struct("<q")
_STATUS = struct.Struct("<qq")  # frame index, 1 read / 0 failed


def _read_frames_forked(read_frame: Callable[[int], np.ndarray], frames: np.ndarray, progress, procs: int) -> None:
    """Fill ``frames[t]`` (a :func:`_shared_array`) with ``read_frame(t)`` for ``t = 1..T-1``:
    ``procs - 1`` forked readers and this process, each taking the next file when done with its last.

    Notes
    -----
    Files are handed out as 8-byte indices in a pipe written before the forks (every process
    reads the next one; end of file: no more work), and each forked reader writes the positions
    straight into ``frames`` and reports ``(index, ok)`` in 16 bytes on a status pipe, which
    the kernel writes whole. Nothing large crosses a pipe, so a reader killed at any moment
    (out of memory) cannot leave this process waiting: the status pipe ends when the last
    reader has exited, and the files a dead reader had taken are then read here. So are files
    a reader failed on, in order, once all are done: the error raised is exactly the serial
    read's (the first bad file in order). On any exception here the readers are killed.
    """
    T = frames.shape[0]
    # At most 512 tokens (4 KiB, the least a pipe holds, so writing them never blocks); longer
    # animations are handed out in blocks of consecutive frames.
    block = -(-(T - 1) // 512)
    token_r, token_w = os.pipe()
    status_r, status_w = os.pipe()
    pids: list[int] = []
    tally = _Tally(T, progress)
    try:
        os.write(token_w, b"".join(_INDEX.pack(t) for t in range(1, T, block)))
        os.close(token_w)
        token_w = -1
        _fork_readers(read_frame, frames, block, (token_r, status_r, status_w), procs, pids)
        os.close(status_w)
        status_w = -1
        for i in _taken_frames(token_r, block, T):
            try:
                frames[i] = read_frame(i)
            except Exception:
                tally.failed.append(i)
            else:
                tally.finished(i)
            tally.take_reports(status_r, block_until_end=False)
        tally.take_reports(status_r, block_until_end=True)
        for pid in pids:
            os.waitpid(pid, 0)
        pids = []
        lost = np.flatnonzero(~tally.ok)  # failed, or taken by a reader that died
        died = np.setdiff1d(lost, tally.failed)
        if died.size:
            log.warning("a process reading frames died (out of memory?); reading its %d frames here", died.size)
        for i in lost.tolist():  # in order: the first bad file raises, as in a serial read
            frames[i] = read_frame(i)
            tally.finished(i)
    finally:
        for pid in pids:  # only after an exception here
            try:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
            except OSError:
                pass
        for fd in (token_r, token_w, status_r, status_w):
            if fd >= 0:
                os.close(fd)


class _Tally:
    """The frames read so far (``ok``), those a reader failed on, and the progress they make."""

    def __init__(self, T: int, progress):
        self.T, self.progress = T, progress
        self.ok = np.zeros(T, dtype=bool)
        self.ok[0] = True
        self.failed: list[int] = []
        self.count = 1

    def finished(self, i: int) -> None:
        self.ok[i] = True
        self.count += 1
        if self.progress is not None:
            self.progress(self.count, self.T)

    def take_reports(self, status_r: int, block_until_end: bool) -> None:
        """The forked readers' ``(index, ok)`` records waiting on the status pipe (all, to its end, if blocking)."""
        os.set_blocking(status_r, block_until_end)
        while True:
            try:
                data = os.read(status_r, 1024 * _STATUS.size)
            except BlockingIOError:
                return
            if not data:
                return
            for i, good in _STATUS.iter_unpack(data):  # whole records: written <= PIPE_BUF at a time
                if good:
                    self.finished(i)
                else:
                    self.failed.append(i)


def _fork_readers(read_frame, frames: np.ndarray, block: int, pipes: tuple, procs: int, pids: list) -> None:
    """Fork up to ``procs - 1`` readers on ``pipes = (token_r, status_r, status_w)``.

    Each pid is appended to ``pids`` as soon as it exists, so that the caller kills every reader
    started if anything (Ctrl-C included) interrupts the forks.
    """
    token_r, status_r, status_w = pipes
    T = frames.shape[0]
    parent = os.getpid()
    for _ in range(procs - 1):
        try:
            pid = os.fork()
        except OSError as exc:  # no more processes allowed: read with those there are
            log.debug("fork failed (%s); reading frames with %d processes", exc, len(pids) + 1)
            break
        if pid == 0:  # pragma: no cover - runs in the forked reader, which never returns
            _forked_reader(read_frame, T, frames, block, token_r, status_r, status_w, parent)
        pids.append(pid)


def _taken_frames(token_r: int, block: int, T: int):
    """The frames this process takes from the token pipe, a block of ``block`` at a time, until
    the pipe is empty; the next token is taken only once the last block is done."""
    while True:
        token = os.read(token_r, _INDEX.size)
        if len(token) < _INDEX.size:
            return
        (start,) = _INDEX.unpack(token)
        yield from range(start, min(start + block, T))


def _forked_reader(read_frame, T, frames, block, token_r, status_r, status_w, parent) -> None:
    """The forked reader's life: take files until none are left, report each, exit.

    Leaves with ``os._exit`` whatever happens, as a forked child must: no ``atexit`` handlers,
    no flushing of buffers copied from the parent, no return into the caller's stack.
    """
    code = 1
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
        os.close(status_r)
        if not _die_with_parent(parent):
            return
        for i in _taken_frames(token_r, block, T):
            try:
                frames[i] = read_frame(i)
                good = 1
            except Exception:  # the parent reads it again and raises the error itself
                good = 0
            os.write(status_w, _STATUS.pack(i, good))
        code = 0
    finally:
        os._exit(code)


def _die_with_parent(parent: int) -> bool:
    """Have the kernel kill this process when ``parent`` exits; False if that cannot be arranged."""
    try:
        import ctypes

        if ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0) != 0:  # PR_SET_PDEATHSIG
            return False
    except Exception:
        return False
    return os.getppid() == parent  # else the parent died before prctl took effect
