"""Resume: an item's content hash and the skip / run / fail decision of :func:`plan`.

An item's hash (:func:`item_hash`) is the sha256 of its input files' names and bytes (streamed;
for a folder every mesh file in natural order, the reference pose included) and of the canonical
JSON of its parameters (:func:`params_json`: every field of ``PipelineParams``, the refinement's
included) with a fingerprint of the code that makes the result (:func:`code_fingerprint`), so a
changed default or algorithm recomputes the items it affects. An item whose
``report.json`` records the same hash and whose listed output files all exist is skipped; anything
else is (re)computed. Standard library only at import time.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Sequence

from .items import BatchItem
from ..segment_job import classify_error

log = logging.getLogger(__name__)

#: Bumped when the hash recipe changes (every item is then recomputed once).
HASH_VERSION = 2

#: The pipeline modules on the segment path (beside every ``nearrigid`` source): what decides an
#: item's results and how they are written. Relative to the ``pipeline`` package.
SEGMENT_PATH = ("params.py", "run.py", "coarse.py", "propagate.py", "max_error.py", "units.py", "colors.py",
                "report.py", "segment_job.py", "export_job.py", "io/outputs.py", "io/writers.py", "io/gltf.py",
                "io/readers.py", "io/mesh_formats.py", "io/ply_format.py", "io/text_scan.py", "io/animation_files.py")

_FINGERPRINT: list[str] = []


def code_fingerprint() -> str:
    """sha256 over the sources that make a result: every ``nearrigid/**/*.py`` and :data:`SEGMENT_PATH`.

    By path (relative, sorted) and bytes; computed once per process. A changed constant, default
    or algorithm changes it, so ``batch`` recomputes items whose results it may change.
    """
    if not _FINGERPRINT:
        import nearrigid

        root = Path(nearrigid.__file__).resolve().parent
        files = sorted(root.rglob("*.py")) + [Path(__file__).resolve().parents[1] / m for m in SEGMENT_PATH]
        h = hashlib.sha256(b"nearrigid-code\0")
        for path in files:
            if path.is_file():
                rel = path.relative_to(root.parent).as_posix() if path.is_relative_to(root.parent) else path.name
                h.update(f"{rel}\0{path.stat().st_size}\0".encode() + path.read_bytes())
        _FINGERPRINT.append(h.hexdigest())
    return _FINGERPRINT[0]


def nearrigid_version() -> str:
    """The installed distribution's version ("unknown" from a source tree); recorded, not hashed."""
    try:
        from importlib.metadata import version

        return version("nearrigid")
    except Exception:  # running from a source tree that is not installed
        return "unknown"


def item_files(item: BatchItem) -> list[Path]:
    """The files ``read_animation`` reads for ``item``: frames in order, then the reference.

    Raises
    ------
    pipeline.errors.InputError
        As ``read_animation`` would: a missing path, an empty folder, a pattern matching nothing.
    """
    from ..io.readers import expand_inputs, resolve_reference

    files, _source, folder = expand_inputs(item.read_arg)
    if item.reference is not None:
        files = files + [resolve_reference(item.reference, folder)]
    return files


def _file_digest(path: Path) -> tuple[int, str]:
    from ..errors import InputError

    h = hashlib.sha256()
    size = 0
    try:
        with open(path, "rb") as f:
            while chunk := f.read(1 << 20):
                h.update(chunk)
                size += len(chunk)
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror or exc})") from None
    return size, h.hexdigest()


def params_json(item: BatchItem) -> str:
    """Canonical JSON of everything besides the input bytes that decides an item's results."""
    fields = {"hash_version": HASH_VERSION, "code": code_fingerprint(),
              "parameters": item.params.to_dict(), "part_meshes": bool(item.part_meshes),
              "reference": Path(item.reference).name if item.reference else None}
    if getattr(item, "export", None):  # absent otherwise: results without an export keep their hash
        fields["export"] = list(item.export)
    return json.dumps(fields, sort_keys=True, separators=(",", ":"))


def item_hash(item: BatchItem) -> dict:
    """``{"hash", "input_hash", "params_hash"}`` (sha256 hex) of an item.

    ``input_hash`` covers every input file's name (not its folder: moving a data tree keeps the
    results), size and bytes in reading order; ``params_hash`` :func:`params_json`; ``hash``
    both. Content only: touching a file without changing it does not recompute.

    Raises
    ------
    pipeline.errors.InputError
        An input path is missing or unreadable.
    """
    h = hashlib.sha256(b"nearrigid-batch-inputs\0")
    for path in item_files(item):
        size, digest = _file_digest(path)
        h.update(f"{path.name}\0{size}\0{digest}\n".encode())
    input_hash = h.hexdigest()
    params_hash = hashlib.sha256(params_json(item).encode()).hexdigest()
    both = hashlib.sha256(f"{input_hash}:{params_hash}".encode()).hexdigest()
    return {"hash": both, "input_hash": input_hash, "params_hash": params_hash}


def item_sources(item: BatchItem) -> list[str]:
    """The item's inputs (and reference) as absolute paths, symbolic links resolved: who owns ``OUTROOT/<name>``."""
    return [os.path.realpath(p) for p in item.all_inputs]


def _other_item(item: BatchItem, outdir: Path, input_hash: str) -> str | None:
    """Why ``outdir`` (a nearrigid result folder) holds another input's results, or None if they are ``item``'s.

    Results of the same sources are the item's; so are those of the same input bytes (a data
    tree moved elsewhere). Anything else (another input of the same name, a ``segment`` result)
    is not replaced.
    """
    try:
        report = json.loads((outdir / "report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None  # an empty folder: check_outdir has vouched for anything else
    batch = report.get("batch") if isinstance(report, dict) else None
    if not isinstance(batch, dict):
        tool = report.get("tool") or f"nearrigid {report.get('command')}" if isinstance(report, dict) else "?"
        source = ((report.get("input") or {}).get("source") or report.get("source")) if isinstance(report, dict) else None
        return f"holds the results of `{tool}` on {source}, not of a batch item"
    if batch.get("sources") == item_sources(item) or batch.get("input_hash") == input_hash:
        return None
    theirs = ", ".join(batch.get("sources") or batch.get("inputs") or ["?"])
    return f"holds the results of {theirs}, not of {', '.join(item_sources(item))} (two inputs of one name)"


def _recorded(outdir: Path) -> dict | None:
    """``report.json`` of a complete result folder, or None."""
    try:
        report = json.loads((outdir / "report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    files = ((report.get("outputs") or {}).get("files")) or []
    if not files or not all((outdir / f).is_file() for f in files):
        return None
    return report


def plan(items: Sequence[BatchItem], outroot, force: bool = False, threads: int = 4) -> list[dict]:
    """Decide what each item needs: ``{"name", "action", "hashes", "reason", "error"...}``.

    ``action`` is ``"skip"`` (results complete with the same hash), ``"run"`` (with ``reason``
    ``new``, ``incomplete``, ``input changed``, ``parameters changed``, ``forced``) or ``"fail"``
    (the inputs cannot be listed or read, or ``OUTROOT/<name>`` cannot take results).
    Input files are hashed on ``threads`` threads (hashlib releases the GIL).
    """
    from concurrent.futures import ThreadPoolExecutor

    from ..io.outputs import OutputDirError, check_outdir

    outroot = Path(outroot)

    def one(item: BatchItem) -> dict:
        entry = {"name": item.name}
        try:
            entry["hashes"] = item_hash(item)
        except Exception as exc:
            kind, message = classify_error(exc, item.inputs[0])
            return {**entry, "action": "fail", "error_kind": kind, "error": message}
        outdir = outroot / item.name
        report = None if force else _recorded(outdir)
        batch = (report or {}).get("batch") or {}
        if report is not None and batch.get("hash") == entry["hashes"]["hash"]:
            return {**entry, "action": "skip", "report": report}
        try:
            check_outdir(outdir, item.all_inputs, force=True)
            other = _other_item(item, outdir, entry["hashes"]["input_hash"]) if outdir.is_dir() else None
            if other is not None:
                raise OutputDirError(outdir, f"{other}; name the items in a manifest "
                                             f"(name = \"...\"), use another OUTROOT, or remove {outdir}")
        except Exception as exc:
            kind, message = classify_error(exc, item.inputs[0])
            return {**entry, "action": "fail", "error_kind": kind, "error": message}
        if force and (outdir / "report.json").exists():
            reason = "forced"
        elif not outdir.exists() and report is None:
            reason = "new"
        elif report is None:
            reason = "incomplete"
        elif batch.get("input_hash") != entry["hashes"]["input_hash"]:
            reason = "input changed"
        else:
            reason = "parameters changed"
        return {**entry, "action": "run", "reason": reason}

    with ThreadPoolExecutor(max(1, threads), thread_name_prefix="batch-hash") as pool:
        return list(pool.map(one, items))
