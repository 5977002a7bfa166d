"""Whose file is it: a file the user named (``export -o F``, ``transfer --cache F``) is replaced
only when nearrigid provably wrote it, and a file lands with its report as one unit.

Proof that an existing ``F`` is ours (:func:`check_replaceable`), either of:

- its report (``F.export.json`` beside it: ``F.glb`` -> ``F.glb.export.json``) is ours
  (``tool`` ``nearrigid export``) and names ``F``'s current sha256 (``file_sha256``, or one of
  the two hashes of a landing that was interrupted, below);
- our id inside the file: glTF ``asset.extras.nearrigid`` (or an ``asset.generator`` starting
  ``nearrigid``, what earlier versions wrote), USD root-layer ``customLayerData["nearrigid"]``
  (or documentation ``written by nearrigid``), Alembic archive application ``nearrigid ...``.

Anything else (another tool's file, a user's notes of that name, a symbolic link) is refused in
one line naming it, before any work and again just before the rename.

Landing a file and its report (:func:`land_with_report`)
--------------------------------------------------------
The new file is complete in a temporary folder beside ``F`` (``F.tmp-PID-HEX/``) and its
sha256 is in the new report. Then, each step one atomic rename:

1. the report becomes a *landing* record: ``state: "landing"``, ``replacing_sha256`` (the file
   there now, or null) and ``landing_sha256`` (the new one), and no description of either;
2. the new file is renamed onto ``F``;
3. the report becomes the new file's report (``file_sha256``).

A kill or a full disk at any point leaves one of: the old pair; the old file with a landing
record; the new file with a landing record; the new pair. A report that describes a file
always describes the one present (:func:`describes`); a landing record says the pair is
incomplete, and both hashes it names prove the file ours, so the next export replaces it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import stat
from pathlib import Path

from ..errors import InputError

log = logging.getLogger(__name__)

#: The key of our id inside the files we write (glTF asset extras, USD customLayerData).
ID_KEY = "nearrigid"
#: ``tool`` of an export report.
EXPORT_TOOL = "nearrigid export"
_CHUNK = 1 << 20


def file_sha256(path) -> str:
    """Hex sha256 of the file's bytes, read in 1 MB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def read_report(path) -> dict | None:
    """The JSON object in ``path`` when it is one of our export reports, else None."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return doc if isinstance(doc, dict) and doc.get("tool") == EXPORT_TOOL else None


def _report_hashes(report: dict | None) -> set:
    if report is None:
        return set()
    return {report.get(k) for k in ("file_sha256", "replacing_sha256", "landing_sha256")} - {None}


def describes(report: dict | None, path) -> bool:
    """True when ``report`` is a complete export report of the file now at ``path`` (its sha256)."""
    return (report is not None and report.get("state", "complete") == "complete" and os.path.isfile(path)
            and report.get("file_sha256") == file_sha256(path))


def _glb_id(path) -> bool:
    with open(path, "rb") as f:
        head = f.read(20)
        if len(head) < 20 or head[:4] != b"glTF" or head[16:20] != b"JSON":
            return False
        size = int.from_bytes(head[12:16], "little")
        if size > 64 * _CHUNK:
            return False
        asset = json.loads(f.read(size).decode("utf-8")).get("asset") or {}
    return ID_KEY in (asset.get("extras") or {}) or str(asset.get("generator", "")).startswith(ID_KEY)


def _usd_id(path) -> bool:
    from pxr import Sdf

    layer = Sdf.Layer.OpenAsAnonymous(str(path))
    if layer is None:
        return False
    return ID_KEY in dict(layer.customLayerData) or layer.documentation.startswith(f"written by {ID_KEY}")


def _abc_id(path) -> bool:
    import alembic3d

    info = alembic3d.Abc.GetArchiveInfo(alembic3d.Abc.IArchive(str(path)))
    return str(info.get("appName", "")).startswith(ID_KEY)


_READERS = {".glb": _glb_id, ".usd": _usd_id, ".usda": _usd_id, ".usdc": _usd_id, ".abc": _abc_id}


def has_our_id(path) -> bool:
    """True when the file carries our id inside (see the module notes); False when it does not or
    cannot be read as its suffix says."""
    reader = _READERS.get(Path(path).suffix.lower())
    if reader is None:
        return False
    try:
        return bool(reader(path))
    except Exception as exc:  # any reader failure only means: no proof
        log.debug("%s: no nearrigid id readable (%s)", path, exc)
        return False


def check_replaceable(dest, report=None) -> None:
    """Refuse (InputError naming it) an existing ``dest`` that nearrigid did not provably write.

    Parameters
    ----------
    dest : path
        The file about to be written; absent is fine.
    report : path, optional
        Its export report; it must itself be ours (or absent), and may prove ``dest`` ours.
    """
    dest = Path(dest)
    if report is not None and os.path.lexists(report) and read_report(report) is None:
        raise InputError(report, "exists and is not a report nearrigid wrote; it would be overwritten: remove it "
                                 "or choose another name")
    if not os.path.lexists(dest):
        return
    mode = os.lstat(dest).st_mode
    if not stat.S_ISREG(mode):
        what = "a symbolic link" if stat.S_ISLNK(mode) else "not a regular file"
        raise InputError(dest, f"exists and is {what}; nearrigid replaces only files it wrote: remove it or "
                               f"choose another name")
    if report is not None and file_sha256(dest) in _report_hashes(read_report(report)):
        return
    if has_our_id(dest):
        return
    raise InputError(dest, "exists and nearrigid did not write it (no report of ours names its sha256, no "
                           "nearrigid id inside): it is not replaced; remove it or choose another name")


def land_with_report(staged, dest, report_path, report: dict, write_json) -> None:
    """Put the complete file ``staged`` at ``dest`` and ``report`` (with its ``file_sha256``) at
    ``report_path``, in the order of the module notes; ``write_json(path, obj)`` writes atomically."""
    from .atomic import recover, replace_file

    dest, report_path = Path(dest), Path(report_path)
    check_replaceable(dest, report_path)  # again: the run may have taken minutes
    old = file_sha256(dest) if dest.is_file() else None
    recover(report_path)
    write_json(report_path, {"tool": EXPORT_TOOL, "state": "landing", "file": report.get("file"),
                             "replacing_sha256": old, "landing_sha256": report["file_sha256"]})
    replace_file(staged, dest)
    write_json(report_path, report)
