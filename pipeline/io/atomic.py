"""Replace a result folder or file in one step, and clean up after runs that were killed.

Every output of nearrigid (``segment`` / ``batch`` result folders, ``transfer`` folders,
``batch-summary.json``, exported files) is built under a temporary sibling name and then put in
place by :func:`replace_dir` or :func:`replace_file`, so a reader, or a run killed at any
instant, only ever sees the old complete result or the new complete one.

Sibling names
-------------
``NAME.tmp-PID-HEX``
    What a run is writing (folder or file). The writer holds an exclusive ``flock`` on it for
    as long as it lives; the kernel drops the lock when the process dies, however it dies.
``NAME.old-PID-HEX``
    Only where the one-step exchange is not available: the previous results, moved aside for
    the instant between two renames.

A run that finds such siblings whose lock nobody holds (:func:`recover`) restores a moved-aside
``.old-`` folder when ``NAME`` itself is missing, removes the rest, and says so in one line.

How the replacement is done
---------------------------
On Linux ``renameat2(..., RENAME_EXCHANGE)`` swaps the new folder and the old one atomically
(through libc's wrapper, or the raw system call where glibc lacks it); the old results, now
under the temporary name, are deleted afterwards, so a kill during the deletion leaves a
complete ``NAME`` and a stray that the next run removes. Elsewhere (or on a file system that
refuses the exchange) the old folder is renamed to ``NAME.old-*`` and the new one renamed in,
with a roll-back if the second rename fails; a kill between the two leaves no ``NAME`` but the
complete ``.old-`` folder, which :func:`recover` puts back. Files are replaced by ``os.replace``,
atomic everywhere.

Only this machine's processes are seen through the locks: two runs writing one ``NAME`` from
different machines over a network file system at the same time are not supported.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import platform
import re
import secrets
import shutil
import sys
from pathlib import Path

log = logging.getLogger(__name__)

RENAME_NOREPLACE = 1
RENAME_EXCHANGE = 2
#: ``renameat2`` system call numbers, for a glibc without the wrapper (before 2.28).
_RENAMEAT2_SYSCALL = {"x86_64": 316, "amd64": 316, "aarch64": 276, "arm64": 276}
_AT_FDCWD = -100

_renameat2_fn = None  # resolved once: a callable (olddirfd, old, newdirfd, new, flags) -> int, or False


def _renameat2():
    global _renameat2_fn
    if _renameat2_fn is None:
        _renameat2_fn = False
        if sys.platform.startswith("linux"):
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            fn = getattr(libc, "renameat2", None)
            if fn is not None:
                fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
                fn.restype = ctypes.c_int
                _renameat2_fn = fn
            elif platform.machine().lower() in _RENAMEAT2_SYSCALL:
                nr = _RENAMEAT2_SYSCALL[platform.machine().lower()]
                sc = libc.syscall
                sc.restype = ctypes.c_long

                def fn(olddirfd, old, newdirfd, new, flags, _sc=sc, _nr=nr):
                    return _sc(ctypes.c_long(_nr), ctypes.c_int(olddirfd), ctypes.c_char_p(old),
                               ctypes.c_int(newdirfd), ctypes.c_char_p(new), ctypes.c_uint(flags))

                _renameat2_fn = fn
    return _renameat2_fn


def rename2(src, dst, flags: int) -> bool:
    """``renameat2(src, dst, flags)``; False when this system or file system cannot do it.

    Parameters
    ----------
    src, dst : str or os.PathLike
    flags : int
        :data:`RENAME_EXCHANGE` (swap two existing paths) or :data:`RENAME_NOREPLACE`.

    Returns
    -------
    bool
        True when done; False when the call is unavailable (not Linux, no such system call, a
        file system without the flag: ``ENOSYS`` / ``EINVAL`` / ``ENOTSUP``).

    Raises
    ------
    OSError
        Any other failure (``ENOENT``, ``EEXIST`` with ``RENAME_NOREPLACE``, ``EACCES``...).
    """
    import ctypes

    fn = _renameat2()
    if not fn:
        return False
    if fn(_AT_FDCWD, os.fsencode(src), _AT_FDCWD, os.fsencode(dst), flags) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), os.fspath(src), None, os.fspath(dst))


def fsync_dir(folder) -> None:
    """Make renames inside ``folder`` durable (a no-op where directories cannot be fsync-ed)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# ------------------------------------------------------------------------------ locks


def _try_lock(fd: int) -> bool | None:
    """Exclusive non-blocking ``flock`` on ``fd``: True on success, False if held, None without fcntl."""
    try:
        import fcntl
    except ImportError:  # Windows: no advisory locks; the PID in the name is the only guard
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return False
        raise
    return True


def _open_locked(path, pid: int) -> int | None:
    """An fd of ``path`` (file or folder) holding its exclusive lock, or None if a live writer has it.

    Without ``fcntl`` the writer counts as alive while a process with ``pid`` exists.
    """
    fd = os.open(path, os.O_RDONLY)
    got = _try_lock(fd)
    if got or (got is None and not _pid_alive(pid)):
        return fd
    os.close(fd)
    return None


def sibling(dest, kind: str) -> Path:
    """``dest.parent / "NAME.KIND-PID-HEX"`` for ``kind`` ``"tmp"`` or ``"old"``."""
    dest = Path(dest)
    return dest.parent / f"{dest.name}.{kind}-{os.getpid()}-{secrets.token_hex(4)}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def _remove(path: str) -> None:
    if os.path.isdir(path) and not os.path.islink(path):
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)


def recover(dest) -> list[str]:
    """Clean up the ``NAME.tmp-*`` / ``NAME.old-*`` siblings of ``dest`` left by dead runs.

    A sibling whose lock a live process holds is left alone. If ``dest`` is missing and a dead
    run's ``.old-`` folder (the previous results, moved aside by the two-rename fallback) is
    there, it is renamed back to ``dest``; every other dead sibling is deleted. What was done is
    logged as one warning line.

    Parameters
    ----------
    dest : str or os.PathLike
        The result folder or file.

    Returns
    -------
    list of str
        One phrase per action (empty when there was nothing to do).
    """
    dest = Path(dest)
    pattern = re.compile(rf"{re.escape(dest.name)}\.(tmp|old)-(\d+)-[0-9a-f]+")
    try:
        found = [(e.name, m.group(1), int(m.group(2))) for e in os.scandir(dest.parent)
                 if (m := pattern.fullmatch(e.name))]
    except OSError:
        return []
    # Old ones first: a moved-aside result is restored before its run's temporaries are removed.
    found.sort(key=lambda x: (x[1] != "old", x[0]))
    restored, removed, held = None, [], []
    for name, kind, pid in found:
        path = os.path.join(dest.parent, name)
        try:
            fd = _open_locked(path, pid)
        except FileNotFoundError:  # another run cleaned it up meanwhile
            continue
        except OSError:  # cannot be opened (no permission): fall back on the PID in the name
            fd = None if _pid_alive(pid) else -1
        if fd is None:
            held.append(name)
            continue
        try:
            if kind == "old" and restored is None and not os.path.lexists(dest) and os.path.isdir(path):
                if not rename2(path, dest, RENAME_NOREPLACE):
                    os.rename(path, dest)
                restored = name
            else:
                _remove(path)
                removed.append(name)
        finally:
            if fd >= 0:
                os.close(fd)
    actions = []
    if restored:
        actions.append(f"restored the previous results from {restored}")
    if removed:
        actions.append(f"removed {', '.join(removed)}")
    if actions:
        fsync_dir(dest.parent)
        log.warning("%s: a killed run left siblings behind: %s", dest, "; ".join(actions))
    if held:
        log.info("%s: %s in use by a running process, left alone", dest, ", ".join(held))
    return actions


# ------------------------------------------------------------------------------ replacing


def _remove_owned(path: str, dest: Path, owned) -> None:
    """Delete the old results at ``path``: all of it, or only the ``owned`` files (then empty folders);
    anything else (added after ``owned`` was listed) is kept in ``NAME.kept-HEX``, said in one warning."""
    if owned is None:
        _remove(path)
        return
    for rel in owned:
        with contextlib.suppress(FileNotFoundError, IsADirectoryError, NotADirectoryError):
            os.unlink(os.path.join(path, rel))
    for dirpath, _dirs, _files in os.walk(path, topdown=False):
        with contextlib.suppress(OSError):
            os.rmdir(dirpath)
    if os.path.lexists(path):
        kept = dest.parent / f"{dest.name}.kept-{secrets.token_hex(4)}"
        try:
            os.rename(path, kept)
        except OSError:  # never an exception here: the caller's clean-up would delete the folder
            kept = path
        log.warning("%s: files nearrigid did not write appeared during the swap; they are kept in %s", dest, kept)


def replace_dir(new, dest, owned=None) -> None:
    """Put the complete folder ``new`` at ``dest`` in one step; delete what ``dest`` held.

    Parameters
    ----------
    new : str or os.PathLike
        A folder on the same file system, normally ``sibling(dest, "tmp")``.
    dest : str or os.PathLike
        Absent, or an existing folder (its contents are replaced, not merged).
    owned : sequence of str, optional
        The relative paths of ``dest``'s files that may be deleted (:func:`pipeline.io.outdir.owned_files`);
        anything else is kept (:func:`_remove_owned`). Default: delete the old folder entirely.

    Notes
    -----
    With ``RENAME_EXCHANGE`` ``dest`` is at every instant either the old folder or the new one;
    without it, between the two renames ``dest`` is missing and the old folder sits in
    ``NAME.old-PID-HEX``, which this process keeps locked until the old folder is deleted, so
    :func:`recover` only restores it once this process is dead.
    """
    new, dest = Path(new), Path(dest)
    if not os.path.lexists(dest):
        # NOREPLACE: a folder that appeared meanwhile must not be silently replaced.
        if not rename2(new, dest, RENAME_NOREPLACE):
            os.rename(new, dest)
        fsync_dir(dest.parent)
        return
    if rename2(new, dest, RENAME_EXCHANGE):
        fsync_dir(dest.parent)
        _remove_owned(os.fspath(new), dest, owned)  # now the old results
        return
    old = sibling(dest, "old")
    fd = os.open(dest, os.O_RDONLY)
    try:
        _try_lock(fd)
        os.rename(dest, old)
        try:
            os.rename(new, dest)
        except BaseException:
            os.rename(old, dest)
            raise
        fsync_dir(dest.parent)
        _remove_owned(os.fspath(old), dest, owned)
    finally:
        os.close(fd)
    if os.path.lexists(old):
        log.warning("could not delete the previous results in %s", old)


def replace_file(new, dest) -> None:
    """Rename the complete file ``new`` onto ``dest`` (atomic on every platform) and make it durable."""
    os.replace(new, dest)
    fsync_dir(Path(dest).parent)


def _naming(exc: OSError, path, inside=None) -> OSError:
    """``exc`` naming ``path`` when it names no file (a ``write`` on a full disk), or with the
    temporary folder ``inside`` in its file name replaced by ``path`` (what the user will look for)."""
    name = exc.filename
    if name is None:
        name = os.fspath(path)
    elif inside is not None and os.fspath(name).startswith(os.fspath(inside) + os.sep):
        name = os.fspath(path) + os.fspath(name)[len(os.fspath(inside)):]
    else:
        return exc
    named = OSError(exc.errno, exc.strerror or str(exc), name)
    named.__cause__ = exc
    return named


@contextlib.contextmanager
def staging_dir(dest, cleanup: bool = True):
    """Create and lock ``dest``'s temporary sibling folder; remove it if the block fails.

    Parameters
    ----------
    dest : str or os.PathLike
        The final folder; its parent is created if needed and :func:`recover` is run on it.
    cleanup : bool
        Run :func:`recover` first.

    Yields
    ------
    Path
        ``NAME.tmp-PID-HEX``: write into it, then call :func:`replace_dir` inside the block.
        The lock is held until the block ends, so no other run mistakes it for a leftover.
    """
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    if cleanup:
        recover(dest)
    tmp = sibling(dest, "tmp")
    os.mkdir(tmp)
    fd = os.open(tmp, os.O_RDONLY)
    try:
        _try_lock(fd)
        yield tmp
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise _naming(exc, dest, tmp) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_file(dest, mode: str = "wb", cleanup: bool = False):
    """Open a locked temporary sibling of ``dest`` that replaces it when the block succeeds.

    Parameters
    ----------
    dest : str or os.PathLike
        The final file; its parent folder is created if needed.
    mode : {"wb", "w"}
        Binary, or text (UTF-8, ``\\n`` line ends).
    cleanup : bool
        Run :func:`recover` on ``dest`` first (for files written straight into a user's folder:
        ``batch-summary.json``, exports; not needed inside a fresh staging folder).

    Yields
    ------
    file object
        Write to it; do not close it. On error the temporary file is removed and ``dest`` is
        left as it was; on success it is flushed, fsync-ed, given the usual mode (``0666`` minus
        the umask) and renamed onto ``dest``.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode: expected 'wb' or 'w', got {mode!r}")
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    if cleanup:
        recover(dest)
    tmp = sibling(dest, "tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        _try_lock(fd)
        kwargs = {} if mode == "wb" else {"encoding": "utf-8", "newline": "\n"}
        with os.fdopen(fd, mode, **kwargs) as f:
            fd = -1  # owned by f now
            yield f
            f.flush()
            os.fsync(f.fileno())
            replace_file(tmp, dest)  # while the lock is still held
    except BaseException as exc:
        if fd >= 0:
            os.close(fd)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise _naming(exc, dest) from None
        raise


@contextlib.contextmanager
def atomic_path(dest):
    """A path ``NAME.tmp-PID-HEX/FILE`` to write ``dest`` at, renamed onto ``dest`` when the block succeeds.

    For writers that need a file name with ``dest``'s extension (USD, Alembic, Blender's FBX
    exporter) instead of an open file. A killed run's folder is removed by :func:`recover`.
    """
    dest = Path(dest)
    with staging_dir(dest) as tmp:
        path = tmp / dest.name
        yield path
        if not path.is_file():
            raise FileNotFoundError(f"the writer did not write {path}")
        replace_file(path, dest)
        shutil.rmtree(tmp, ignore_errors=True)
