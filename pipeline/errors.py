"""The one error type for bad files: ``InputError`` naming the file and the problem.

The CLI catches it once and prints ``str(error)``: a single line ``"<path>: <problem>"``.
"""

from __future__ import annotations

import os

import nearrigid


class InputError(nearrigid.InputError):
    """A file (or folder, or glob) that cannot be read as a mesh or an animation.

    Parameters
    ----------
    path : str or os.PathLike
        The file the problem is in (the folder or pattern when no single file is to blame).
    problem : str
        What is wrong, saying what was expected and what was found. Newlines are folded into
        spaces so the message stays one line.

    Attributes
    ----------
    path : str
    problem : str

    Notes
    -----
    It subclasses :class:`nearrigid.InputError` (a ``ValueError``), so one ``except`` in the CLI
    catches bad files and bad arrays alike. ``args`` is ``(path, problem)`` so the exception
    survives pickling across process pools (``pipeline.batch``).
    """

    def __init__(self, path, problem: str):
        self.path = os.fspath(path) if isinstance(path, os.PathLike) else str(path)
        self.problem = " ".join(str(problem).split())
        super().__init__(self.path, self.problem)

    def __str__(self) -> str:
        return f"{self.path}: {self.problem}"


def regular_file(path, what: str = "input"):
    """``path`` as a ``pathlib.Path`` when it is a regular file (symbolic links followed), else
    :class:`InputError` naming it: a FIFO, a device, a socket or a folder would make a reader
    block or fail deep down. Only ``stat`` is called, so a FIFO is never opened."""
    import stat
    from pathlib import Path

    path = Path(path)
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise InputError(path, f"no such file ({what})") from None
    except OSError as exc:
        raise InputError(path, f"cannot be read ({what}: {exc.strerror or exc})") from None
    if stat.S_ISREG(mode):
        return path
    kind = ("a folder" if stat.S_ISDIR(mode) else "a FIFO (named pipe)" if stat.S_ISFIFO(mode)
            else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "a socket" if stat.S_ISSOCK(mode)
            else "not a regular file")
    raise InputError(path, f"is {kind}; expected a regular file ({what})")
