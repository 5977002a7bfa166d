"""Which folders nearrigid may replace: the checks on ``OUTDIR`` and the marker that proves a folder ours.

The protocol
------------
Every result folder (``segment``, a ``batch`` item, ``transfer``) is built in a fresh temporary
folder; :func:`seal` then lists every file in it in ``report.json`` (``outputs.files`` and their
sizes in ``outputs.sizes``, with a random ``outputs.run_id`` and ``outputs.format``) and writes
the marker :data:`MARKER` last: ``{"format", "run_id", "report_sha256"}``. A folder is ours only
when its marker names the run id its ``report.json`` records and the hash of that very
``report.json``, and it holds nothing but the listed files, each of its recorded size
(:func:`owned_files`). ``--force`` and ``batch`` replace an existing ``OUTDIR`` only then; a
folder with files nearrigid did not write is refused in one line naming them (nothing is deleted
or moved), and so is a folder with a ``report.json`` but no marker (an older nearrigid's results,
or a user's). At the swap only the listed files are deleted (:func:`pipeline.io.atomic.replace_dir`).

Before any computation :func:`check_outdir` also refuses an ``OUTDIR`` that is, holds or lies in
an input; is not a folder; is a mount point; is the current folder or one of its parents; or
whose parent (or itself) is not writable. A replaced folder's mode and owner are given to the new
one (:func:`adopt`).
"""

from __future__ import annotations

import errno
import glob
import hashlib
import json
import os
import secrets
import stat
from pathlib import Path

from ..errors import InputError

#: The marker file, written last into every result folder.
MARKER = ".nearrigid-result"
#: Version of the marker and of ``report.json``'s ``outputs`` listing.
FORMAT_VERSION = 1
_SHOWN = 5  # foreign files named in a refusal


class OutputDirError(InputError):
    """``OUTDIR`` cannot be used: it exists with results (no ``force``), is a file, holds the input or files not ours."""


def _real(p) -> Path:
    return Path(os.path.realpath(p))


def _input_paths(inputs) -> list[Path]:
    """Existing paths named by ``inputs`` (paths, glob patterns, or a list of them)."""
    if inputs is None:
        return []
    items = [inputs] if isinstance(inputs, (str, os.PathLike)) else list(inputs)
    out = []
    for item in items:
        if item is None:
            continue
        p = Path(item)
        if p.exists():
            out.append(p)
        elif any(c in str(item) for c in "*?["):
            out += [Path(h) for h in glob.glob(str(item))]
    return out


# ------------------------------------------------------------------------------ the marker


def seal(folder, report: dict, write_json) -> dict:
    """List every file of the finished ``folder`` in ``report``, write ``report.json``, then the marker.

    Parameters
    ----------
    folder : path
        The temporary result folder, complete but for ``report.json``.
    report : dict
        Its ``"outputs"`` entry (a dict, created if missing) gains ``files`` (``report.json``
        first, then every other file, relative POSIX paths), ``sizes`` (bytes of each but
        ``report.json``), ``run_id`` and ``format``.
    write_json : callable
        ``write_json(path, obj)`` (:func:`pipeline.io.writers.write_json`).

    Returns
    -------
    dict
        ``report`` as written.
    """
    folder = Path(folder)
    sizes = {}
    for dirpath, _dirs, files in os.walk(folder):
        for name in files:
            rel = (Path(dirpath) / name).relative_to(folder).as_posix()
            if rel not in ("report.json", MARKER):
                sizes[rel] = os.lstat(Path(dirpath) / name).st_size
    run_id = secrets.token_hex(8)
    outputs = dict(report.get("outputs") or {})
    outputs.update(files=["report.json", *sorted(sizes)], sizes=dict(sorted(sizes.items())), run_id=run_id,
                   format=FORMAT_VERSION, marker=MARKER)
    report = {**report, "outputs": outputs}
    write_json(folder / "report.json", report)
    digest = hashlib.sha256((folder / "report.json").read_bytes()).hexdigest()
    write_json(folder / MARKER, {"format": FORMAT_VERSION, "run_id": run_id, "report_sha256": digest})
    return report


def _refuse(given, problem: str):
    raise OutputDirError(given, problem)


def _read_ours(folder: Path, given) -> dict:
    """``report.json`` of ``folder`` if the marker vouches for it; else :class:`OutputDirError`."""
    remedy = "nearrigid will not delete it: move it away or choose another output folder"
    if not (folder / MARKER).is_file():
        what = "has a report.json but no nearrigid marker (" + MARKER + "): results of an older nearrigid, or " \
               "not nearrigid's" if (folder / "report.json").exists() else \
               "is not empty and has no report.json: it does not look like nearrigid results"
        _refuse(given, f"{what}; {remedy}")
    try:
        marker = json.loads((folder / MARKER).read_text(encoding="utf-8"))
        raw = (folder / "report.json").read_bytes()
        report = json.loads(raw)
        ok = (isinstance(marker, dict) and marker.get("format") == FORMAT_VERSION
              and marker.get("report_sha256") == hashlib.sha256(raw).hexdigest()
              and (report.get("outputs") or {}).get("run_id") == marker.get("run_id"))
    except (OSError, ValueError, AttributeError):
        ok = False
    if not ok:
        _refuse(given, f"its {MARKER} does not match its report.json (edited, or copied from elsewhere); {remedy}")
    return report


def owned_files(folder, given=None) -> list[str]:
    """The files of ``folder`` nearrigid wrote (marker included), refusing a folder that holds others.

    Parameters
    ----------
    folder : path
        An existing, non-empty folder.
    given : path, optional
        The name to show (as the user typed it).

    Returns
    -------
    list of str
        Relative POSIX paths: the listed files and the marker.

    Raises
    ------
    OutputDirError
        No marker, a marker that does not vouch for ``report.json``, a file or folder not
        listed (named, the first few), a listed file of another size or type (changed since).
    """
    folder = Path(folder)
    given = folder if given is None else given
    outputs = _read_ours(folder, given).get("outputs") or {}
    sizes = dict(outputs.get("sizes") or {})
    listed = set(outputs.get("files") or []) | {MARKER}
    foreign, changed = [], []
    for dirpath, dirs, files in os.walk(folder):
        here = Path(dirpath)
        rel_dir = here.relative_to(folder).as_posix()
        if rel_dir != "." and not any(f.startswith(rel_dir + "/") for f in listed):
            foreign.append(rel_dir + "/")
            dirs[:] = []
            continue
        for name in files + [d for d in dirs if (here / d).is_symlink()]:
            rel = (here / name).relative_to(folder).as_posix()
            st = os.lstat(here / name)
            if rel not in listed:
                foreign.append(rel)
            elif not stat.S_ISREG(st.st_mode) or (rel in sizes and st.st_size != sizes[rel]):
                changed.append(rel)
    if foreign:
        shown = ", ".join(sorted(foreign)[:_SHOWN]) + (f" and {len(foreign) - _SHOWN} more" if len(foreign) > _SHOWN else "")
        _refuse(given, f"holds files nearrigid did not write ({shown}); nothing was deleted: move them out of the "
                       f"folder, or choose another output folder")
    if changed:
        _refuse(given, f"files nearrigid wrote were changed since ({', '.join(sorted(changed)[:_SHOWN])}); nothing "
                       f"was deleted: move the folder away, or choose another output folder")
    return sorted(listed)


def adopt(new, old) -> None:
    """Give the folder ``new`` the mode and owner of the folder ``old`` it is about to replace."""
    st = os.stat(old)
    os.chmod(new, stat.S_IMODE(st.st_mode))
    if (st.st_uid, st.st_gid) != (os.stat(new).st_uid, os.stat(new).st_gid):
        try:
            os.chown(new, st.st_uid, st.st_gid)
        except PermissionError:  # not root: keep the group at least, if we belong to it
            try:
                os.chown(new, -1, st.st_gid)
            except PermissionError:
                pass


# ------------------------------------------------------------------------------ checking OUTDIR


def _check_against_inputs(given, target: Path, inputs) -> None:
    for p in _input_paths(inputs):
        rp = _real(p)
        if rp == target:
            _refuse(given, "is the input itself; choose another output folder")
        if target in rp.parents:
            _refuse(given, f"contains the input {p}; choose an output folder outside the inputs")
        if rp.is_dir() and rp in target.parents:
            _refuse(given, f"is inside the input folder {p}; choose an output folder outside the inputs")


def _check_place(given, target: Path) -> None:
    """Refuse the current folder or a parent of it, a mount point, an unwritable parent or folder."""
    cwd = _real(os.getcwd())
    if target == cwd or target in cwd.parents:
        _refuse(given, "is the current folder or contains it; nearrigid replaces OUTDIR as a whole: give a new "
                       "folder (e.g. -o results)")
    if target.is_dir() and os.path.ismount(target):
        _refuse(given, "is a mount point, which cannot be replaced by a rename; give a folder inside it "
                       f"(e.g. -o {Path(given) / 'results'})")
    parent = target.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    for folder in [parent] + ([target] if target.is_dir() else []):
        if not os.access(folder, os.W_OK | os.X_OK):
            raise PermissionError(errno.EACCES, "is not writable (nearrigid builds the results beside OUTDIR and "
                                                "swaps them in); choose another output folder", str(folder))
    if target.is_dir() and os.geteuid() != 0 and os.stat(target).st_uid != os.geteuid():
        _refuse(given, "belongs to another user; nearrigid replaces OUTDIR as a whole and could not keep its owner: "
                       "give a folder inside it")


def check_outdir(outdir, inputs=None, force: bool = False) -> Path:
    """Refuse an ``OUTDIR`` that cannot take new results; return its resolved path.

    Parameters
    ----------
    outdir : str or os.PathLike
    inputs : path, pattern or sequence of them, optional
        What the results are computed from (files, folders, the reference mesh).
    force : bool
        Allow replacing an existing non-empty ``OUTDIR`` that nearrigid wrote (:func:`owned_files`).

    Returns
    -------
    Path
        ``outdir`` with symbolic links resolved: the folder that will be replaced.

    Raises
    ------
    OutputDirError
        ``OUTDIR`` is an input, contains one, or lies inside an input folder; is not a folder; is a
        mount point, the current folder or one of its parents; belongs to another user; is
        non-empty and ``force`` is off; or, with ``force``, is not provably nearrigid's
        (:func:`owned_files`).
    PermissionError
        ``OUTDIR`` or the folder it is created in is not writable (an environment error).
    """
    given = Path(outdir)
    target = _real(given)
    _check_against_inputs(given, target, inputs)
    if (target.exists() or given.is_symlink()) and not target.is_dir():
        _refuse(given, "exists and is not a folder")
    _check_place(given, target)
    if not target.exists():
        return target
    try:
        entries = [e.name for e in os.scandir(target)]
    except OSError as exc:
        _refuse(given, f"cannot list the folder ({exc.strerror or exc})")
    if entries and not force:
        _refuse(given, f"already exists and is not empty ({len(entries)} entries, results of an earlier run?); use "
                       f"--force to replace it")
    if entries:
        owned_files(target, given)
    return target
