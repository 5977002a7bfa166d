"""One batch at a time per ``OUTROOT``: an exclusive ``flock`` on ``OUTROOT/.nearrigid-batch.lock``.

A second ``nearrigid batch`` on the same ``OUTROOT`` refuses in one line naming the first one's
process (an environment error, exit 3), or waits for it with ``--wait``. The kernel drops the
lock when the holder dies, however it dies, so a killed batch never blocks the next one. The
lock file stays (deleting it would let two runs lock two different files); it is hidden, so
folder searches skip it. Only this machine's processes are seen: two batches on one ``OUTROOT``
from different machines of a network file system are not kept apart. Standard library only.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
from pathlib import Path

log = logging.getLogger(__name__)

LOCK_NAME = ".nearrigid-batch.lock"


def _holder(fd: int) -> str:
    try:
        text = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
    except OSError:
        text = ""
    return f"pid {text}" if text.isdigit() else "another process"


@contextlib.contextmanager
def outroot_lock(outroot, wait: bool = False):
    """Hold ``OUTROOT``'s batch lock for the block.

    Parameters
    ----------
    outroot : path
        An existing folder.
    wait : bool
        Wait for another batch to finish instead of refusing.

    Raises
    ------
    BlockingIOError
        Another batch holds the lock and ``wait`` is off: one line naming ``OUTROOT`` and the
        other run's process id.
    """
    try:
        import fcntl
    except ImportError:  # Windows: no advisory locks
        yield
        return
    path = Path(outroot) / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if not wait:
                raise BlockingIOError(errno.EWOULDBLOCK, f"another nearrigid batch ({_holder(fd)}) is writing into "
                                                         f"this folder; wait for it to end, or run with --wait",
                                      str(outroot)) from None
            log.info("%s: waiting for the batch (%s) writing here", outroot, _holder(fd))
            fcntl.flock(fd, fcntl.LOCK_EX)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)
