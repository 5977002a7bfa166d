"""``nearrigid batch``: segment many animations, resumably, one failure never stopping the rest.

Items
-----
An input is an animation in any form ``nearrigid segment`` reads (a folder of per-frame meshes,
an ``.npz``, a quoted glob, a ``.pc2`` next to its mesh) or a folder tree searched for them
(:func:`find_animations`). A TOML manifest (:func:`read_manifest`) lists inputs with per-item
parameters over shared ``[defaults]``. Each item ``<name>`` gets ``OUTROOT/<name>/`` holding
exactly what ``segment`` writes: :func:`run_item` calls the same ``read_animation`` ->
``segment_animation`` -> ``write_results`` (atomic folder swap), adding a ``"batch"`` entry to
``report.json``.

Resume
------
An item's hash (:func:`item_hash`) is the sha256 of its input files' names and bytes (streamed;
for a folder every mesh file in natural order, the reference pose included), of the canonical JSON
of its parameters and of the nearrigid version. An item whose ``report.json`` records the same
hash and whose listed output files all exist is skipped; anything else is (re)computed. Thanks to
``write_results`` an item folder is either complete or absent, so a killed run is resumed by
running it again: unfinished items are redone, finished ones skipped.

Execution
---------
Locally a ``spawn`` process pool of ``jobs`` workers, each with its BLAS/OpenMP thread count set
in the environment before the worker imports numpy (``cpus // jobs`` threads, at least 1, unless
the variable is already set), SIGINT ignored (the parent decides), SIGTERM turned into a clean exit
(the item's temporary folder is removed) and, on Linux, killed when the parent dies. A worker that
dies (segfault, out of memory) breaks the pool: the items that were running are then rerun one at a
time in their own pool, so only the culprit is recorded as failed, and the batch goes on. With a
Dask scheduler address the same :func:`run_item` tasks go to a ``dask.distributed`` cluster (the
input and output folders must be visible to the workers under the same paths); a task whose worker
keeps dying ends as ``KilledWorker`` and is recorded as failed.

Every item ends ``done``, ``skipped`` or ``failed`` (or, on Ctrl-C, ``interrupted`` / ``pending``),
listed in ``OUTROOT/batch-summary.json`` (:func:`run_batch`).

This module imports only the standard library at import time (the CLI builds its parser from
:func:`setup`); numpy, the pipeline and dask are imported where they are used.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import glob
import hashlib
import json
import logging
import math
import os
import re
import secrets
import shutil
import signal
import socket
import sys
import time
import traceback
from collections import deque
from pathlib import Path
from typing import Callable, Sequence

log = logging.getLogger(__name__)

SUMMARY_NAME = "batch-summary.json"
SUMMARY_VERSION = 1
#: Bumped when the hash recipe changes (every item is then recomputed once).
HASH_VERSION = 1

#: Environment variables that size the thread pools of BLAS / OpenMP in a worker.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
                    "NUMEXPR_NUM_THREADS")

MESH_EXTENSIONS = (".obj", ".ply", ".off", ".stl")  # pipeline.readers.MESH_EXTENSIONS (checked in the tests)

_GLOB_CHARS = re.compile(r"[*?\[]")
_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]+")
_LEFTOVER = re.compile(r"\.(tmp|old)-(\d+)-[0-9a-f]+")
_MAX_NAME = 96


# ============================================================================== parameters


def _param_types() -> dict[str, type]:
    """Flat parameter name -> type: ``PipelineParams`` fields, ``SegmentParams`` fields, ``parts``."""
    from nearrigid import SegmentParams

    from .run import PipelineParams

    out = {}
    for cls in (PipelineParams, SegmentParams):
        obj = cls()
        for f in dataclasses.fields(cls):
            if f.name != "segment":
                out[f.name] = type(getattr(obj, f.name))
    out["parts"] = bool
    return out


def make_params(values: dict, where: str = "parameters"):
    """``(PipelineParams, parts)`` from flat parameter values (unset ones keep their defaults).

    Parameters
    ----------
    values : dict
        ``{"gamma": 0.2, "target_faces": 2000, "parts": True, ...}``: any field of
        :class:`pipeline.run.PipelineParams` or :class:`nearrigid.SegmentParams`, and ``parts``
        (also write one mesh per part). Dashes in names are read as underscores.
    where : str
        What to name in error messages (the manifest and item).

    Returns
    -------
    params : PipelineParams
    parts : bool

    Raises
    ------
    pipeline.errors.InputError
        Unknown name, wrong type, non-finite number or a value the parameters refuse.
    """
    import nearrigid
    from nearrigid import SegmentParams

    from .errors import InputError
    from .run import PipelineParams

    types = _param_types()
    seg_names = {f.name for f in dataclasses.fields(SegmentParams)}
    pipe, seg, parts = {}, {}, False
    for raw, value in values.items():
        key = str(raw).replace("-", "_")
        want = types.get(key)
        if want is None:
            raise InputError(where, f"unknown parameter {raw!r}; expected one of {', '.join(sorted(types))}")
        if want is bool:
            ok = isinstance(value, bool)
        elif want is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        else:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            value = float(value) if ok else value
        if not ok:
            raise InputError(where, f"{key} = {value!r}: expected {'a finite number' if want is float else want.__name__}")
        if key == "parts":
            parts = value
        elif key in seg_names:
            seg[key] = value
        else:
            pipe[key] = value
    try:
        params = PipelineParams(segment=SegmentParams(**seg), **pipe)
    except nearrigid.InputError as exc:
        raise InputError(where, str(exc)) from None
    if params.target_faces < 1:
        raise InputError(where, f"target_faces = {params.target_faces}: expected a positive integer")
    return params, parts


# ============================================================================== items


@dataclasses.dataclass(frozen=True)
class BatchItem:
    """One animation of a batch.

    Attributes
    ----------
    name : str
        Its result folder ``OUTROOT/<name>``: filesystem-safe, unique in the batch.
    inputs : tuple of str
        What :func:`pipeline.readers.read_animation` is given: one path or pattern, or several
        files (a ``.pc2`` and its mesh, a list of frames).
    reference : str or None
        The reference-pose mesh of a folder or file list (``segment --reference``).
    params : PipelineParams
    parts : bool
        Also write ``parts/`` (``segment --parts``).
    origin : str
        Where the item came from (command-line input or manifest entry), for messages.
    """

    name: str
    inputs: tuple
    reference: str | None
    params: object
    parts: bool = False
    origin: str = ""

    @property
    def read_arg(self):
        """``inputs`` the way ``read_animation`` takes them (one path, or a list)."""
        return self.inputs[0] if len(self.inputs) == 1 else list(self.inputs)

    @property
    def all_inputs(self) -> list[str]:
        """Every path the results are computed from (for the output-folder checks)."""
        return list(self.inputs) + ([self.reference] if self.reference else [])


def _natural_key(name: str):
    parts = re.split(r"(\d+)", name.lower())
    return tuple((int(p), "") if i % 2 else (-1, p) for i, p in enumerate(parts)), name


def _is_result_folder(names: set) -> bool:
    return "report.json" in names and "labels.npy" in names


def _mesh_for_cache(pc2: Path, meshes: list[Path]) -> Path | None:
    same = [m for m in meshes if m.stem == pc2.stem]
    if same:
        return same[0]
    return meshes[0] if len(meshes) == 1 else None


def _animations_in_folder(folder: Path, files: list[str]) -> list[tuple[tuple, tuple]]:
    """``(inputs, relative name parts)`` of the animations directly in ``folder``."""
    paths = [folder / f for f in sorted(files, key=_natural_key) if not f.startswith(".")]
    meshes = [p for p in paths if p.suffix.lower() in MESH_EXTENSIONS]
    found = []
    used = set()
    for pc2 in (p for p in paths if p.suffix.lower() == ".pc2"):
        mesh = _mesh_for_cache(pc2, [m for m in meshes if m not in used])
        if mesh is not None:
            used.add(mesh)
            found.append(((str(pc2), str(mesh)), (pc2.stem,)))
        else:  # read_animation will say that the cache needs exactly one mesh
            found.append(((str(pc2),), (pc2.stem,)))
    found += [((str(p),), (p.stem,)) for p in paths if p.suffix.lower() == ".npz"]
    rest = [m for m in meshes if m not in used]
    if rest:
        # The folder itself when all its meshes are frames (so --reference names resolve in it).
        inputs = (str(folder),) if len(rest) == len(meshes) else tuple(str(m) for m in rest)
        found.insert(0, (inputs, ()))
    return found


def find_animations(root, exclude: Sequence = ()) -> list[tuple[tuple, tuple]]:
    """Animations in a folder tree, in natural order.

    Parameters
    ----------
    root : str or os.PathLike
        A folder.
    exclude : sequence of paths
        Folders not to enter (the batch's ``OUTROOT``).

    Returns
    -------
    list of (inputs, rel)
        ``inputs`` a tuple of paths for ``read_animation``; ``rel`` the name parts relative to
        ``root`` (``()`` for meshes directly in ``root``). A folder holding mesh files is one
        animation (its frames; a ``.pc2`` takes the mesh with its stem, or the only mesh, out of
        them); every ``.npz`` and ``.pc2`` is one. Hidden folders, nearrigid result folders
        (``report.json`` + ``labels.npy``), the temporary folders of a result swap and ``exclude``
        are skipped.
    """
    root = Path(root)
    skip = {os.path.realpath(p) for p in exclude}
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        dirnames[:] = sorted(
            (d for d in dirnames if not d.startswith(".") and not _LEFTOVER.search(d)
             and os.path.realpath(here / d) not in skip),
            key=_natural_key)
        if _is_result_folder(set(filenames)):
            dirnames[:] = []
            continue
        rel = here.relative_to(root).parts
        for inputs, sub in _animations_in_folder(here, filenames):
            found.append((inputs, rel + sub))
    return found


def _safe_name(text: str) -> str:
    name = _UNSAFE.sub("_", text).lstrip(".-_") or "item"
    if len(name) > _MAX_NAME:
        name = name[:_MAX_NAME - 9] + "-" + hashlib.sha256(text.encode()).hexdigest()[:8]
    return name


def _expand_cli_input(text: str, exclude: Sequence) -> list[tuple[tuple, str]]:
    """``(inputs, wanted name)`` for one command-line or manifest input."""
    from .errors import InputError

    p = Path(text)
    if not p.exists():
        if not _GLOB_CHARS.search(text):
            raise InputError(p, "no such file or folder")
        hits = sorted(glob.glob(text), key=lambda h: _natural_key(h))
        if not hits:
            raise InputError(text, "nothing matches this pattern")
        if all(os.path.isfile(h) and Path(h).suffix.lower() in MESH_EXTENSIONS for h in hits):
            # The frames of one animation, as `segment 'run/frame_*.obj'` reads them.
            parent = p.parent
            base = parent.name if parent.name and not _GLOB_CHARS.search(str(parent)) else Path.cwd().name
            return [((text,), base)]
        out = []
        for h in hits:  # several animations (e.g. 'data/*.npz'): each match on its own
            if os.path.isdir(h) or Path(h).suffix.lower() in (".npz", ".pc2"):
                try:
                    out += _expand_cli_input(h, exclude)
                except InputError:
                    if not os.path.isdir(h):
                        raise
        if not out:
            raise InputError(text, "no animations among the files and folders this pattern matches")
        return out
    if p.is_file():
        if p.suffix.lower() == ".pc2":
            siblings = [q for q in sorted(p.parent.iterdir(), key=lambda q: _natural_key(q.name))
                        if q.is_file() and q.suffix.lower() in MESH_EXTENSIONS and not q.name.startswith(".")]
            mesh = _mesh_for_cache(p, siblings)
            return [((text, str(mesh)) if mesh is not None else (text,), p.stem)]
        return [((text,), p.stem)]
    found = find_animations(p, exclude)
    if not found:
        raise InputError(p, f"no animations found in this folder tree (folders of {'/'.join(MESH_EXTENSIONS)} "
                            f"frames, .npz or .pc2 files)")
    top = p.resolve().name or "item"
    return [(inputs, "__".join(rel) if rel else top) for inputs, rel in found]


def _assign_names(wanted: list[tuple[str, bool, str]]) -> list[str]:
    """Unique names from ``(name, explicit, key)``; auto names colliding get ``-2``, ``-3`` ...

    Within a group of colliding automatic names the one with the smallest ``key`` (the resolved
    input) keeps the plain name, so the result depends only on the set of inputs.
    """
    from .errors import InputError

    taken = {SUMMARY_NAME.lower()}
    out: list[str | None] = [None] * len(wanted)
    for i, (name, explicit, _) in enumerate(wanted):
        if explicit:
            if name.lower() in taken:
                raise InputError(name, "item name used twice (or reserved); names must be unique")
            taken.add(name.lower())
            out[i] = name
    groups: dict[str, list[int]] = {}
    for i, (name, explicit, _) in enumerate(wanted):
        if not explicit:
            groups.setdefault(name.lower(), []).append(i)
    for members in groups.values():
        members.sort(key=lambda i: wanted[i][2])
        for i in members:
            base, n, name = wanted[i][0], 1, wanted[i][0]
            while name.lower() in taken:
                n += 1
                name = f"{base}-{n}"
            taken.add(name.lower())
            out[i] = name
    return out  # type: ignore[return-value]


# ------------------------------------------------------------------------------ manifest

MANIFEST_EXAMPLE = """\
# batch.toml: relative paths are relative to this file
[defaults]                 # any segment parameter, for every item
target_faces = 3000
gamma = 0.12
parts = false

[[item]]
input = "horse-gallop"     # a folder of frames, an .npz, a glob, or a folder tree
name = "horse"             # optional: the result folder (default: from the path)
reference = "horse-gallop.obj"
gamma = 0.2                # overrides [defaults] and the command line

[[item]]
input = ["run.pc2", "run.obj"]   # a point cache and its mesh
"""

_ITEM_KEYS = ("input", "name", "reference")


def read_manifest(path) -> tuple[dict, list[dict]]:
    """Read a batch manifest (TOML; see :data:`MANIFEST_EXAMPLE`).

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    defaults : dict
        Flat parameters of ``[defaults]``.
    entries : list of dict
        One per ``[[item]]``: ``input`` (tuple of str, resolved against the manifest's folder),
        ``name`` (str or None), ``reference`` (str or None), ``params`` (dict), ``where`` (str).

    Raises
    ------
    pipeline.errors.InputError
        Naming the manifest: unreadable, not TOML, unknown keys or wrong types.
    """
    from .errors import InputError

    try:
        import tomllib
    except ImportError:  # Python 3.10: the same parser as a package
        try:
            import tomli as tomllib
        except ImportError:
            raise InputError(path, "reading a manifest needs Python 3.11 or the tomli package") from None
    path = Path(path)
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except FileNotFoundError:
        raise InputError(path, "no such manifest") from None
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(path, f"not valid TOML ({exc})") from None
    unknown = set(doc) - {"defaults", "item"}
    if unknown:
        raise InputError(path, f"unknown top-level key(s) {', '.join(sorted(unknown))}; expected [defaults] and "
                               f"[[item]] tables")
    defaults = doc.get("defaults", {})
    if not isinstance(defaults, dict):
        raise InputError(path, "[defaults] must be a table of parameters")
    make_params(defaults, f"{path}: [defaults]")  # fail early on a bad default
    items = doc.get("item", [])
    if not isinstance(items, list) or not all(isinstance(e, dict) for e in items):
        raise InputError(path, "items must be [[item]] tables")
    base = path.parent
    entries = []
    for i, e in enumerate(items, start=1):
        where = f"{path}: item {i}"
        raw = e.get("input")
        if isinstance(raw, str) and raw:
            inputs = (raw,)
        elif isinstance(raw, list) and raw and all(isinstance(s, str) and s for s in raw):
            inputs = tuple(raw)
        else:
            raise InputError(where, "needs input = \"path\" (or a list of paths)")
        inputs = tuple(str(base / s) if not os.path.isabs(s) else s for s in inputs)
        name, reference = e.get("name"), e.get("reference")
        for key, value in (("name", name), ("reference", reference)):
            if value is not None and not (isinstance(value, str) and value):
                raise InputError(where, f"{key} must be a non-empty string, got {value!r}")
        if name is not None and _safe_name(name) != name:
            raise InputError(where, f"name {name!r} is not a safe folder name (letters, digits, . _ + -); "
                                    f"e.g. {_safe_name(name)!r}")
        if reference is not None and not os.path.isabs(reference):
            # A bare name inside the input folder (as `segment --reference` takes it), else
            # relative to the manifest like every other path.
            in_folder = Path(inputs[0]) / reference
            reference = str(in_folder if len(inputs) == 1 and in_folder.is_file() else base / reference)
        params = {k: v for k, v in e.items() if k not in _ITEM_KEYS}
        make_params({**defaults, **params}, where)
        entries.append({"input": inputs, "name": name, "reference": reference, "params": params, "where": where})
    return defaults, entries


def collect_items(inputs: Sequence = (), manifest=None, overrides: dict | None = None,
                  outroot=None) -> list[BatchItem]:
    """The items of a batch, named and with their parameters.

    Parameters
    ----------
    inputs : sequence of str
        Command-line inputs: animations or folder trees (:func:`find_animations`).
    manifest : path, optional
        A TOML manifest (:func:`read_manifest`); its items follow the command-line ones.
    overrides : dict, optional
        Flat parameters from the command line. Precedence: built-in defaults < manifest
        ``[defaults]`` < ``overrides`` < a manifest item's own values.
    outroot : path, optional
        Not searched when it lies inside an input tree.

    Returns
    -------
    list of BatchItem
        In input order; an animation reached twice with the same parameters is listed once.
        Names are the input's relative path under its searched folder joined by ``__`` (or its
        file / folder name), made filesystem-safe; colliding names get ``-2``, ``-3`` ...
        (see :func:`_assign_names`).

    Raises
    ------
    pipeline.errors.InputError
        A missing input, a folder tree without animations, a bad manifest or parameter.
    """
    from .errors import InputError

    overrides = dict(overrides or {})
    exclude = [outroot] if outroot is not None else []
    defaults, entries = read_manifest(manifest) if manifest is not None else ({}, [])
    if outroot is not None:
        target = os.path.realpath(outroot)
        for text in list(inputs) + [s for e in entries for s in e["input"]]:
            if os.path.isdir(text) and os.path.realpath(text) == target:
                raise InputError(outroot, f"is the input folder {text}; choose an output folder outside the inputs")
    raw = []  # (inputs, reference, flat parameters, wanted name, explicit, origin)
    for text in inputs:
        for found, wanted in _expand_cli_input(str(text), exclude):
            raw.append((found, None, {**defaults, **overrides}, _safe_name(wanted), False, str(text)))
    for e in entries:
        if len(e["input"]) > 1:
            expanded = [(e["input"], e["name"] or Path(e["input"][0]).stem)]
        else:
            expanded = _expand_cli_input(e["input"][0], exclude)
            if len(expanded) > 1 and e["reference"] is not None:
                raise InputError(e["where"], f"reference= needs one animation, but {e['input'][0]} holds "
                                             f"{len(expanded)}")
            if e["name"] is not None and len(expanded) > 1:  # a named tree prefixes its items' names
                expanded = [(f, f"{e['name']}__{w}") for f, w in expanded]
        explicit = e["name"] is not None and len(expanded) == 1
        for found, wanted in expanded:
            raw.append((found, e["reference"], {**defaults, **overrides, **e["params"]},
                        e["name"] if explicit else _safe_name(wanted), explicit, e["where"]))

    items, wanted_names, seen = [], [], set()
    for found, reference, values, wanted, explicit, origin in raw:
        params, parts = make_params(values, origin)
        real = tuple(os.path.realpath(f) for f in found)
        key = (real, os.path.realpath(reference) if reference else None, json.dumps(params.to_dict(), sort_keys=True),
               parts)
        if key in seen:
            continue
        seen.add(key)
        items.append(BatchItem(name="", inputs=tuple(found), reference=reference, params=params, parts=parts,
                               origin=origin))
        wanted_names.append((wanted, explicit, "\0".join(real)))
    return [dataclasses.replace(it, name=n) for it, n in zip(items, _assign_names(wanted_names))]


# ============================================================================== hashing


def nearrigid_version() -> str:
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
    from .readers import expand_inputs, resolve_reference

    files, _source, folder = expand_inputs(item.read_arg)
    if item.reference is not None:
        files = files + [resolve_reference(item.reference, folder)]
    return files


def _file_digest(path: Path) -> tuple[int, str]:
    from .errors import InputError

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
    return json.dumps({"hash_version": HASH_VERSION, "nearrigid": nearrigid_version(),
                       "parameters": item.params.to_dict(), "parts": bool(item.parts),
                       "reference": Path(item.reference).name if item.reference else None},
                      sort_keys=True, separators=(",", ":"))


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


# ============================================================================== one item (the task)


@dataclasses.dataclass(frozen=True)
class ItemTask:
    """What a worker needs to compute one item (picklable)."""

    name: str
    inputs: tuple
    reference: str | None
    params: object
    parts: bool
    outdir: str
    batch: dict  # recorded in report.json: name, hashes, inputs
    command: tuple = ()


def _worker_info() -> dict:
    return {"host": socket.gethostname(), "pid": os.getpid(),
            "threads": {v: os.environ.get(v) for v in THREAD_VARIABLES[:3]}}


def _one_line(text) -> str:
    return " ".join(str(text).split())


def classify_error(exc: BaseException, source: str = "") -> tuple[str, str]:
    """``(kind, message)`` of an item's exception: ``"input"`` for bad files, arrays, parameters,
    simplification and file-system errors (``segment`` exits 2 on those), ``"internal"`` else."""
    import nearrigid

    from .coarse import SimplificationError
    from .errors import InputError

    if isinstance(exc, SimplificationError):
        return "input", _one_line(f"{source}: simplification failed: {exc}")
    if isinstance(exc, InputError):
        return "input", _one_line(exc)
    if isinstance(exc, nearrigid.InputError):
        msg = _one_line(exc)
        return "input", msg if not source or msg.startswith(source) else f"{source}: {msg}"
    if isinstance(exc, OSError):
        if exc.filename is not None:
            return "input", _one_line(f"{exc.filename}: {exc.strerror or exc}")
        return "input", _one_line(exc) or type(exc).__name__
    if isinstance(exc, MemoryError):
        return "internal", "out of memory"
    return "internal", _one_line(f"{type(exc).__name__}: {exc}")


def run_item(task: ItemTask) -> dict:
    """Compute one item: read, segment, write ``task.outdir`` exactly as ``nearrigid segment``.

    Parameters
    ----------
    task : ItemTask

    Returns
    -------
    dict
        The item's outcome (JSON-ready): ``name``, ``status`` (``"done"`` or ``"failed"``),
        ``seconds``, ``worker``; when done ``n_parts`` and ``rigidity_error``; when failed
        ``error_kind`` (``"input"`` / ``"internal"``), ``error`` (one line) and, for internal
        errors, ``traceback``. Exceptions never escape (``KeyboardInterrupt`` / ``SystemExit`` do,
        after ``write_results`` has removed its temporary folder).
    """
    t0 = time.perf_counter()
    out = {"name": task.name, "status": "failed", "worker": _worker_info()}
    source = str(task.inputs[0])
    try:
        from .outputs import write_results
        from .readers import read_animation
        from .run import segment_animation

        read_arg = task.inputs[0] if len(task.inputs) == 1 else list(task.inputs)
        anim = read_animation(read_arg, reference=task.reference)
        source = anim.source
        t_read = time.perf_counter() - t0
        result = segment_animation(anim, task.params)
        inputs = list(task.inputs) + ([task.reference] if task.reference else [])
        write_results(task.outdir, anim, result, task.params, parts=task.parts, force=True, inputs=inputs,
                      extra_report={"timings": {"read": t_read}, "command": list(task.command),
                                    "batch": dict(task.batch)})
        out.update(status="done", n_parts=int(result.n_parts), rigidity_error=float(result.rigidity.overall))
    except Exception as exc:
        kind, message = classify_error(exc, source)
        out.update(error_kind=kind, error=message)
        if kind == "internal":
            out["traceback"] = "".join(traceback.format_exception(exc))
    out["seconds"] = time.perf_counter() - t0
    return out


# ============================================================================== local pool


def _cpus() -> int:
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def worker_threads(jobs: int) -> int:
    """BLAS / OpenMP threads per local worker: the usable CPUs shared among ``jobs`` workers."""
    return max(1, _cpus() // max(1, jobs))


class _WorkerEnvironment:
    """Set the thread variables for spawned workers (absent ones only), restore them afterwards."""

    def __init__(self, threads: int):
        self.values = {v: str(threads) for v in THREAD_VARIABLES if v not in os.environ}

    def __enter__(self):
        os.environ.update(self.values)
        return self

    def __exit__(self, *exc):
        for v in self.values:
            os.environ.pop(v, None)


def _sigterm_exit(signum, frame):
    raise SystemExit(128 + signum)


def _init_worker(parent: int) -> None:
    """Pool initializer: the parent handles Ctrl-C; SIGTERM exits cleanly; die with the parent."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _sigterm_exit)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
        except Exception:  # no prctl: an orphan finishes its item (atomically) and exits
            pass
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("nearrigid: %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    root.setLevel(logging.WARNING)


def _died_message(procs) -> str:
    codes = [p.exitcode for p in procs if p.exitcode not in (None, 0)]
    if codes and codes[0] < 0:
        try:
            how = f"killed by {signal.Signals(-codes[0]).name}"
        except ValueError:
            how = f"killed by signal {-codes[0]}"
    elif codes:
        how = f"exit code {codes[0]}"
    else:
        how = "terminated abruptly"
    return (f"the worker process died while computing this item ({how}: out of memory, or a crash in native "
            f"code)")


def _pool(jobs, ctx):
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_init_worker, initargs=(os.getpid(),))


def _processes(pool) -> list:
    # ProcessPoolExecutor keeps its worker processes in a private dict (stable since 3.3); needed
    # to stop them on Ctrl-C and to tell how a dead one ended.
    return list((getattr(pool, "_processes", None) or {}).values())


def _stop_pool(pool, grace: float = 10.0) -> None:
    """Cancel what has not started and end the workers: SIGTERM (clean exit), then SIGKILL."""
    procs = _processes(pool)
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + grace
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join(1.0)


def _run_isolated(task: ItemTask, ctx, fn, tracker) -> dict:
    """Run one item alone in a fresh one-worker pool; a dead worker is then this item's fault."""
    from concurrent.futures import FIRST_COMPLETED, wait
    from concurrent.futures.process import BrokenProcessPool

    pool = _pool(1, ctx)
    try:
        fut = pool.submit(fn, task)
        procs = _processes(pool)
        tracker.running.add(task.name)
        while not wait([fut], timeout=1.0, return_when=FIRST_COMPLETED)[0]:
            tracker.tick()
        try:
            return fut.result()
        except BrokenProcessPool:
            for p in procs:
                p.join(5.0)
            return _failed(task.name, "internal", _died_message(procs))
        except Exception as exc:
            return _failed(task.name, "internal", _one_line(f"{type(exc).__name__}: {exc}"))
    except BaseException:
        _stop_pool(pool)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _run_local(tasks: list, jobs: int, tracker, fn=None) -> None:
    """Run ``tasks`` on a spawn process pool of ``jobs`` workers, reporting to ``tracker``."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, wait
    from concurrent.futures.process import BrokenProcessPool

    fn = fn or run_item
    ctx = multiprocessing.get_context("spawn")
    queue = deque(tasks)
    with _WorkerEnvironment(worker_threads(jobs)):
        while queue:
            pool = _pool(min(jobs, len(queue)), ctx)
            inflight: dict = {}
            suspects: list = []
            broken = False
            try:
                while (queue or inflight) and not broken:
                    while queue and len(inflight) < jobs:
                        try:
                            fut = pool.submit(fn, queue[0])
                        except BrokenProcessPool:
                            broken = True
                            break
                        task = queue.popleft()
                        inflight[fut] = task
                        tracker.running.add(task.name)
                    if broken:
                        break
                    done, _ = wait(inflight, timeout=1.0, return_when=FIRST_COMPLETED)
                    tracker.tick()
                    for fut in done:
                        task = inflight.pop(fut)
                        try:
                            tracker.finished(fut.result())
                        except BrokenProcessPool:
                            suspects.append(task)
                            broken = True
                        except Exception as exc:  # e.g. an outcome that could not be pickled
                            tracker.finished(_failed(task.name, "internal", _one_line(f"{type(exc).__name__}: {exc}")))
                # Every future of a broken pool fails; the culprit is among those that were running.
                suspects += list(inflight.values())
                inflight.clear()
            except BaseException:
                _stop_pool(pool)
                raise
            pool.shutdown(wait=True, cancel_futures=True)
            if suspects:
                log.warning("a worker process died; rerunning %s one at a time", ", ".join(t.name for t in suspects))
                for task in suspects:
                    tracker.finished(_run_isolated(task, ctx, fn, tracker))


def _run_here(tasks: list, tracker, fn=None) -> None:
    """Run ``tasks`` one after another in this process (``--jobs 0``: debugging, no isolation)."""
    fn = fn or run_item
    for task in tasks:
        tracker.running.add(task.name)
        tracker.finished(fn(task))


# ============================================================================== Dask


def _dask_wait(client_wait, futures: dict, tracker, on_killed) -> None:
    """Report every future of ``futures`` (future -> task) as it completes; ``on_killed(task, exc)``
    for a task whose workers died (``KilledWorker``)."""
    pending = set(futures)
    while pending:
        try:
            res = client_wait(list(pending), timeout=1.0, return_when="FIRST_COMPLETED")
        except TimeoutError:
            tracker.tick()
            continue
        tracker.tick()
        for fut in res.done:
            task = futures[fut]
            if fut.status == "finished":
                tracker.finished(fut.result())
                continue
            exc = fut.exception() if fut.status == "error" else None
            if type(exc).__name__ == "KilledWorker":
                on_killed(task, exc)
            else:
                what = _one_line(f"{type(exc).__name__}: {exc}") if exc is not None else f"task {fut.status}"
                tracker.finished(_failed(task.name, "internal", what))
        pending = set(res.not_done)


def _run_dask(tasks: list, scheduler: str, tracker, fn=None) -> dict:
    """Submit ``tasks`` to the Dask scheduler at ``scheduler``; returns the backend description.

    A worker's death fails every task it held once Dask's retries
    (``distributed.scheduler.allowed-failures``) are used up, innocent queued ones included, so
    such tasks are submitted again one at a time, as the local pool does: only a task that kills
    a worker while alone on the cluster is recorded as failed.
    """
    from .errors import InputError

    fn = fn or run_item
    try:
        from distributed import Client, wait
    except ImportError:
        raise InputError(scheduler, "--scheduler needs dask.distributed: pip install 'nearrigid[cluster]'") from None
    try:
        # Connect timeout: dask's distributed.comm.timeouts.connect (30 s unless configured).
        client = Client(scheduler)
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError(scheduler, f"cannot connect to the Dask scheduler ({_one_line(exc) or type(exc).__name__})") from None
    workers = len(client.scheduler_info().get("workers", {}))
    run_id = secrets.token_hex(4)
    futures: dict = {}
    killed: list = []

    def submit(task, attempt):
        fut = client.submit(fn, task, key=f"nearrigid-batch-{task.name}-{run_id}-{attempt}", pure=False)
        futures[fut] = task
        tracker.running.add(task.name)
        return {fut: task}

    def last_death(task, exc):
        first = _one_line(exc).split(". ")[0]
        tracker.finished(_failed(task.name, "internal", f"the Dask worker computing this item died, also with the "
                                                        f"item alone on the cluster ({type(exc).__name__}: {first})"))

    try:
        batch_futures = {}
        for task in tasks:
            batch_futures.update(submit(task, 0))
        _dask_wait(wait, batch_futures, tracker, lambda task, exc: killed.append(task))
        if killed:
            log.warning("a Dask worker died; resubmitting %s one at a time", ", ".join(t.name for t in killed))
        for task in killed:
            _dask_wait(wait, submit(task, 1), tracker, last_death)
    except BaseException:
        if futures:
            client.cancel(list(futures))
        raise
    finally:
        client.close()
    return {"kind": "dask", "scheduler": scheduler, "workers": workers}


# ============================================================================== the batch


def _failed(name: str, kind: str, message: str, **extra) -> dict:
    return {"name": name, "status": "failed", "error_kind": kind, "error": message, **extra}


def _fmt_seconds(s: float) -> str:
    s = max(0, int(round(s)))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


class _Tracker:
    """Outcomes of a running batch: one progress bar on stderr, a line per finished item, the summary file."""

    def __init__(self, items, outroot: Path, meta: dict, quiet: bool, stream=None, save_interval: float = 2.0):
        self.items = list(items)
        self.outroot = outroot
        self.meta = meta
        self.quiet = quiet
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.outcomes: dict[str, dict] = {}
        self.running: set = set()
        self.t_start = time.monotonic()
        self.t_compute: float | None = None
        self.to_compute = 0
        self.computed = 0
        self.save_interval = save_interval
        self._saved = 0.0
        self._bar_drawn = False
        self._drawn_at = 0.0

    # --------------------------------------------------------------- counts and drawing
    def counts(self) -> dict:
        c = {"total": len(self.items), "done": 0, "skipped": 0, "failed": 0, "interrupted": 0, "pending": 0}
        for o in self.outcomes.values():
            c[o["status"]] = c.get(o["status"], 0) + 1
        c["pending"] += len(self.items) - len(self.outcomes)
        return c

    def _bar_text(self) -> str:
        c = self.counts()
        finished = c["done"] + c["skipped"] + c["failed"]
        width = 24
        filled = int(width * finished / max(1, c["total"]))
        left = c["total"] - finished
        eta = "--"
        if self.computed and self.t_compute is not None:
            rate = (time.monotonic() - self.t_compute) / self.computed
            eta = _fmt_seconds(rate * max(0, self.to_compute - self.computed))
        elif left == 0:
            eta = "0s"
        skipped = f" ({c['skipped']} unchanged)" if c["skipped"] else ""
        return (f"batch [{'#' * filled}{'.' * (width - filled)}] {finished}/{c['total']}: "
                f"{c['done'] + c['skipped']} done{skipped}, {c['failed']} failed, {left} left, ETA {eta}")

    def _clear(self):
        if self._bar_drawn:
            self.stream.write("\r\x1b[K")
            self._bar_drawn = False

    def tick(self, force: bool = False):
        now = time.monotonic()
        if not self.quiet and self.tty and (force or now - self._drawn_at >= 0.5):
            self._clear()
            self.stream.write(self._bar_text())
            self.stream.flush()
            self._bar_drawn = True
            self._drawn_at = now
        if now - self._saved >= self.save_interval:
            self.save()

    def line(self, text: str):
        if self.quiet:
            return
        self._clear()
        self.stream.write(text + "\n")
        self.stream.flush()
        self.tick(force=True)

    # --------------------------------------------------------------- events
    def start_computing(self, n: int):
        self.to_compute = n
        self.t_compute = time.monotonic()

    def finished(self, outcome: dict, computed: bool = True, announce: bool = True):
        """Record an item's outcome; ``computed`` when a worker ran it (for the ETA)."""
        name = outcome["name"]
        self.running.discard(name)
        self.outcomes[name] = {**self.outcomes.get(name, {}), **outcome}
        self.computed += bool(computed)
        if announce:
            c = self.counts()
            k = c["done"] + c["skipped"] + c["failed"]
            self.line(f"[{k}/{c['total']}] {describe(self.outcomes[name])}")
        self.tick()

    def close(self):
        if self.tty and not self.quiet:
            self._clear()
            self.stream.write(self._bar_text() + "\n")
            self.stream.flush()
        self.save()

    # --------------------------------------------------------------- summary
    def summary(self) -> dict:
        elapsed = time.monotonic() - self.t_start
        compute = time.monotonic() - self.t_compute if self.t_compute is not None else 0.0
        c = self.counts()
        items = []
        for it in self.items:
            o = dict(self.outcomes.get(it.name) or {"name": it.name, "status": "pending"})
            o.setdefault("inputs", list(it.inputs))
            o.setdefault("reference", it.reference)
            o.setdefault("outdir", str(self.outroot / it.name))
            items.append(o)
        return {
            "summary_version": SUMMARY_VERSION,
            "tool": "nearrigid batch",
            **self.meta,
            "updated": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "counts": c,
            "seconds": elapsed,
            "compute_seconds": compute,
            "animations_per_minute": (60.0 * c["done"] / compute) if c["done"] and compute > 0 else None,
            "items": items,
        }

    def save(self):
        from .writers import write_json

        self._saved = time.monotonic()
        try:
            write_json(self.outroot / SUMMARY_NAME, self.summary())
        except OSError as exc:
            log.warning("could not write %s (%s)", self.outroot / SUMMARY_NAME, exc)


def describe(o: dict) -> str:
    """One line for a finished item."""
    st = o["status"]
    if st == "done":
        return f"done     {o['name']}: {o.get('n_parts')} parts, rigidity error {o.get('rigidity_error', 0):.3f}, " \
               f"{o.get('seconds', 0):.1f} s" + (f" ({o['reason']})" if o.get("reason") not in (None, "new") else "")
    if st == "skipped":
        return f"skipped  {o['name']}: unchanged"
    if st == "failed":
        return f"FAILED   {o['name']}: {o.get('error')}"
    return f"{st:<8} {o['name']}"


@dataclasses.dataclass
class BatchSummary:
    """What :func:`run_batch` returns: ``summary`` is the content of ``batch-summary.json``."""

    path: Path
    summary: dict

    @property
    def items(self) -> list[dict]:
        return self.summary["items"]

    @property
    def counts(self) -> dict:
        return self.summary["counts"]

    @property
    def exit_code(self) -> int:
        """0 all done or skipped; 1 an item failed with an internal error; 2 items failed on bad input."""
        failed = [o for o in self.items if o["status"] == "failed"]
        if any(o.get("error_kind") == "internal" for o in failed):
            return 1
        return 2 if failed else 0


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


def _remove_stale(outroot: Path, name: str) -> None:
    """Delete ``<name>.tmp-PID-*`` / ``<name>.old-PID-*`` left by a killed run whose PID is gone.

    Only this machine's processes can be checked: two batches writing one ``OUTROOT`` from
    different machines at the same time are not supported.
    """
    pattern = re.compile(rf"{re.escape(name)}\.(tmp|old)-(\d+)-[0-9a-f]+")
    try:
        entries = list(os.scandir(outroot))
    except OSError:
        return
    for e in entries:
        m = pattern.fullmatch(e.name)
        if not m:
            continue
        pid = int(m.group(2))
        try:
            os.kill(pid, 0)
            continue  # still running (or another user's): leave it
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        shutil.rmtree(e.path, ignore_errors=True)
        log.info("removed %s left by an interrupted run", e.path)


def plan(items: Sequence[BatchItem], outroot, force: bool = False, threads: int = 4) -> list[dict]:
    """Decide what each item needs: ``{"name", "action", "hashes", "reason", "error"...}``.

    ``action`` is ``"skip"`` (results complete with the same hash), ``"run"`` (with ``reason``
    ``new``, ``incomplete``, ``input changed``, ``parameters changed``, ``forced``) or ``"fail"``
    (the inputs cannot be listed or read, or ``OUTROOT/<name>`` cannot take results).
    Input files are hashed on ``threads`` threads (hashlib releases the GIL).
    """
    from concurrent.futures import ThreadPoolExecutor

    from .outputs import check_outdir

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


def run_batch(items: Sequence[BatchItem], outroot, jobs: int | None = None, scheduler: str | None = None,
              force: bool = False, quiet: bool = False, stream=None, command: Sequence[str] = (),
              _task: Callable | None = None) -> BatchSummary:
    """Compute every item that is not already done; write ``OUTROOT/batch-summary.json``.

    Parameters
    ----------
    items : sequence of BatchItem
        From :func:`collect_items`.
    outroot : str or os.PathLike
        Created if needed; item ``name`` goes to ``outroot/name``.
    jobs : int, optional
        Local worker processes (default: every usable CPU); ``0`` runs the items in this
        process one after another (debugging: no isolation from hard crashes). Ignored with
        ``scheduler``.
    scheduler : str, optional
        A Dask scheduler address (``tcp://host:port``): run the items there instead.
    force : bool
        Recompute items whose results are up to date.
    quiet : bool
        No progress bar and no per-item lines.
    stream : file object, optional
        Where progress goes (default ``sys.stderr``).
    command : sequence of str
        The command line, recorded in every report and the summary.

    Returns
    -------
    BatchSummary
        ``exit_code`` 0 when every item is done or skipped, 2 when items failed on bad input,
        1 when one failed with an internal error (an exception in the algorithm, a dead worker).

    Raises
    ------
    pipeline.errors.InputError
        ``outroot`` is not a folder; the scheduler cannot be reached.
    KeyboardInterrupt
        After stopping the workers (their items' temporary folders removed) and writing the
        summary with ``interrupted`` and ``pending`` items; a rerun redoes exactly those.
    """
    from .errors import InputError
    from .report import machine_info, package_versions

    outroot = Path(outroot)
    if outroot.exists() and not outroot.is_dir():
        raise InputError(outroot, "exists and is not a folder")
    try:
        outroot.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(outroot, f"cannot create the output folder ({exc.strerror or exc})") from None
    items = list(items)
    jobs = _cpus() if jobs is None else int(jobs)
    if jobs < 0:
        raise InputError("--jobs", f"expected 0 or more workers, got {jobs}")
    backend = ({"kind": "dask", "scheduler": scheduler} if scheduler else
               {"kind": "in-process"} if jobs == 0 else
               {"kind": "local", "jobs": jobs, "threads_per_worker": worker_threads(jobs)})
    meta = {"created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), "outroot": str(outroot),
            "command": list(command), "backend": backend, "nearrigid": nearrigid_version(),
            "versions": package_versions(), "machine": machine_info()}
    tracker = _Tracker(items, outroot, meta, quiet, stream)

    by_name = {it.name: it for it in items}
    tasks = []
    for entry in plan(items, outroot, force):
        it = by_name[entry["name"]]
        base = {"name": it.name, "hash": (entry.get("hashes") or {}).get("hash")}
        if entry["action"] == "skip":
            rep = entry["report"]
            tracker.finished({**base, "status": "skipped", "n_parts": rep.get("n_parts"),
                              "rigidity_error": rep.get("rigidity_error"), "created": rep.get("created")},
                             computed=False, announce=False)
        elif entry["action"] == "fail":
            tracker.finished({**_failed(it.name, entry["error_kind"], entry["error"]), **base}, computed=False)
        else:
            _remove_stale(outroot, it.name)
            tracker.outcomes[it.name] = {**base, "status": "pending", "reason": entry["reason"]}
            batch = {"name": it.name, **entry["hashes"], "inputs": list(it.inputs), "reference": it.reference,
                     "parts": it.parts, "nearrigid": nearrigid_version()}
            tasks.append(ItemTask(name=it.name, inputs=it.inputs, reference=it.reference, params=it.params,
                                  parts=it.parts, outdir=str(outroot / it.name), batch=batch, command=tuple(command)))
    skipped = tracker.counts()["skipped"]
    if skipped:
        tracker.line(f"{skipped} of {len(items)} items unchanged since their last run: skipped")
    tracker.start_computing(len(tasks))
    tracker.tick(force=True)
    try:
        if tasks:
            if scheduler:
                tracker.meta["backend"] = _run_dask(tasks, scheduler, tracker, _task)
            elif jobs == 0:
                _run_here(tasks, tracker, _task)
            else:
                _run_local(tasks, jobs, tracker, _task)
    except BaseException as exc:
        for name in list(tracker.running):
            tracker.outcomes[name] = {**tracker.outcomes.get(name, {}), "name": name, "status": "interrupted"}
        tracker.running.clear()
        tracker.close()
        if isinstance(exc, KeyboardInterrupt) and not quiet:
            c = tracker.counts()
            print(f"nearrigid: batch interrupted: {c['done']} done, {c['interrupted']} interrupted, {c['pending']} "
                  f"not started; run the same command again to resume", file=tracker.stream)
        raise
    tracker.close()
    return BatchSummary(outroot / SUMMARY_NAME, tracker.summary())


# ============================================================================== output for people


def summary_table(summary: dict, max_rows: int = 40) -> str:
    """The short table ``nearrigid batch`` prints at the end: items (all, or the failed ones when
    there are more than ``max_rows``) and one line of counts and throughput."""
    items = summary["items"]
    rows = items if len(items) <= max_rows else [o for o in items if o["status"] not in ("done", "skipped")]
    lines = []
    if rows:
        w = max(4, max(len(o["name"]) for o in rows))
        lines.append(f"{'item':<{w}}  {'status':<11} {'parts':>5}  {'rigidity':>8}  {'seconds':>7}  note")
        for o in rows:
            parts = "" if o.get("n_parts") is None else str(o["n_parts"])
            rig = "" if o.get("rigidity_error") is None else f"{o['rigidity_error']:.3f}"
            sec = "" if o["status"] != "done" or o.get("seconds") is None else f"{o['seconds']:.1f}"
            reason = o.get("reason") if o["status"] == "done" and o.get("reason") != "new" else None
            note = o.get("error") or reason or ("unchanged" if o["status"] == "skipped" else "")
            if len(note) > 100:
                note = note[:97] + "..."
            lines.append(f"{o['name']:<{w}}  {o['status']:<11} {parts:>5}  {rig:>8}  {sec:>7}  {note}".rstrip())
    c = summary["counts"]
    rate = summary.get("animations_per_minute")
    extra = [f"{c[k]} {k}" for k in ("interrupted", "pending") if c.get(k)]
    lines.append(
        f"{c['total']} items: {c['done']} done, {c['skipped']} skipped (unchanged), {c['failed']} failed"
        + ("".join(f", {e}" for e in extra))
        + f" in {_fmt_seconds(summary['seconds'])}"
        + (f" ({rate:.2f} animations/minute)" if rate else "")
        + f"; summary in {Path(summary['outroot']) / SUMMARY_NAME}")
    return "\n".join(lines)


# ============================================================================== command line

EPILOG = f"""\
examples:
  nearrigid batch ../shared/data -o out/all
      every animation under ../shared/data (folders of frames, .npz, .pc2 + mesh), one result
      folder each: out/all/horse-gallop/, out/all/lion-poses/ ... (names: the path under the
      searched folder joined by __); run it again and only new or changed items are computed
  nearrigid batch a.npz b.npz frames/ -o out --jobs 2 --gamma 0.2
      three animations on two worker processes, one parameter changed for all
  nearrigid batch --manifest batch.toml -o out
      inputs and per-item parameters from a TOML file (see below)
  nearrigid batch ../shared/data -o out --scheduler tcp://scheduler:8786
      run the same items on a Dask cluster (pip install 'nearrigid[cluster]'; the workers must
      see the input and output folders under the same paths)

manifest (TOML; parameters: the segment options' names with underscores, plus band_width,
fine_band, n_landmarks, max_features, smooth, simplify, refine, parts; precedence: built-in
defaults < [defaults] < command-line options < the item's own values):
{MANIFEST_EXAMPLE}
resume: an item whose OUTROOT/<name>/report.json records the same hash of its input files,
parameters and nearrigid version is skipped; a changed input or parameter recomputes it. Ctrl-C
or a killed run leaves no half-written item folder; run the same command again to resume.

outputs: OUTROOT/<name>/ exactly as `nearrigid segment` writes it (report.json gains a "batch"
entry), and OUTROOT/{SUMMARY_NAME} listing every item's status, error and timing (with the
traceback of an internal error).

exit status: 0 every item done or unchanged, 2 an item failed on bad input (or bad arguments),
1 an item failed with an internal error; 130 interrupted.
"""


def setup(p: argparse.ArgumentParser) -> None:
    """Arguments of ``nearrigid batch``."""
    from .cli import HELP_DEFAULTS as d
    from .cli import _finite_float, _positive_int

    def jobs_type(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number of workers, got {text!r}") from None
        if v < 0:
            raise argparse.ArgumentTypeError(f"expected 0 or more workers, got {v}")
        return v

    p.add_argument("input", nargs="*", metavar="INPUT",
                   help="an animation (anything `nearrigid segment` reads) or a folder tree searched for them")
    p.add_argument("-o", "--output", required=True, metavar="OUTROOT", help="one result folder per item goes here")
    p.add_argument("--manifest", metavar="FILE", help="TOML file listing inputs with per-item parameters (see below)")
    p.add_argument("-j", "--jobs", type=jobs_type, metavar="N",
                   help=f"worker processes (default: all {_cpus()} usable CPUs); 0 runs the items in this process "
                        f"(debugging)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run on a Dask distributed cluster, e.g. tcp://host:8786")
    p.add_argument("--force", action="store_true", help="recompute every item, even those that are up to date")
    p.add_argument("--dry-run", action="store_true", help="list the items and what would be done, compute nothing")
    p.add_argument("--parts", action="store_true", help="also write parts/part_XX.ply for every item")
    g = p.add_argument_group("parameters for every item (as in `nearrigid segment`)")
    g.add_argument("--target-faces", type=_positive_int, metavar="N", help=f"coarse face count (default {d['target_faces']})")
    g.add_argument("--no-simplify", action="store_true", help="segment the original meshes directly (slow)")
    g.add_argument("--no-refine", action="store_true", help="keep the propagated boundaries")
    for name in ("delta", "epsilon", "gamma", "alpha", "stop_area"):
        g.add_argument(f"--{name.replace('_', '-')}", type=_finite_float, metavar="X", dest=name,
                       help=f"see `nearrigid segment --help` (default {d[name]})")


def _overrides(args: argparse.Namespace) -> dict:
    out = {k: getattr(args, k) for k in ("target_faces", "delta", "epsilon", "gamma", "alpha", "stop_area")
           if getattr(args, k, None) is not None}
    if args.no_simplify:
        out["simplify"] = False
    if args.no_refine:
        out["refine"] = False
    if args.parts:
        out["parts"] = True
    return out


def run(args: argparse.Namespace) -> int:
    """``nearrigid batch``: collect, plan, run, print the table; the exit code of :class:`BatchSummary`."""
    from .errors import InputError

    if not args.input and not args.manifest:
        raise InputError("batch", "no inputs: give animations or folders, or --manifest FILE")
    if args.scheduler and args.jobs is not None:
        log.warning("--jobs is ignored with --scheduler (the cluster's workers run the items)")
    items = collect_items(args.input, manifest=args.manifest, overrides=_overrides(args), outroot=args.output)
    if not items:
        raise InputError(args.manifest or "batch", "no items to run")
    command = ["nearrigid", *getattr(args, "argv", ["batch"])]
    if args.dry_run:
        entries = plan(items, args.output, args.force)
        w = max(len(it.name) for it in items)
        for it, e in zip(items, entries):
            what = {"skip": "skip (unchanged)", "run": f"run ({e.get('reason')})",
                    "fail": f"fail: {e.get('error')}"}[e["action"]]
            print(f"{it.name:<{w}}  {what:<28} {' '.join(it.inputs)}")
        return 0
    summary = run_batch(items, args.output, jobs=args.jobs, scheduler=args.scheduler, force=args.force,
                        quiet=args.quiet, command=command)
    if args.quiet:
        for o in summary.items:
            if o["status"] == "failed":
                print(f"nearrigid: error: {o['name']}: {o.get('error')}", file=sys.stderr)
    else:
        print(summary_table(summary.summary))
    return summary.exit_code
