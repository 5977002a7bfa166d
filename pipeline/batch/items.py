"""The items of a batch: parameters, the TOML manifest, names; :func:`collect_items` puts them together.

:func:`make_params` checks flat parameter values (manifest tables, command-line overrides) and
builds ``PipelineParams``; :func:`read_manifest` reads ``[defaults]`` and ``[[item]]`` tables;
:func:`collect_items` expands every input (:mod:`pipeline.batch.find`), merges the parameters
(built-in < ``[defaults]`` < command line < the item's own), drops duplicates and gives each item
a unique, filesystem-safe name. Standard library only at import time.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
from pathlib import Path
from typing import Sequence

from .find import _expand_cli_input
from .summary import SUMMARY_NAME

_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]+")
_MAX_NAME = 96


# ============================================================================== parameters


def _param_types() -> dict[str, type]:
    """Flat parameter name -> type: the fields of ``PipelineParams``, ``SegmentParams`` and ``RefineParams``."""
    from nearrigid import SegmentParams
    from nearrigid.refinement.params import RefineParams

    from ..params import PipelineParams

    out = {}
    for cls in (PipelineParams, SegmentParams, RefineParams):
        obj = cls()
        for f in dataclasses.fields(cls):
            if f.name not in ("segment", "refinement"):
                out[f.name] = type(getattr(obj, f.name))
    # Fields whose default is None: their type when given.
    out["parts"], out["max_error"] = int, float
    out["part_meshes"] = bool
    return out


def _checked(key: str, value, want: type, where: str):
    """``value`` as a ``want`` (an int is a float), or :class:`pipeline.errors.InputError` naming ``key``."""
    from ..errors import InputError

    if want is bool:
        ok = isinstance(value, bool)
    elif want is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif want is str:
        ok = isinstance(value, str)
    else:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        value = float(value) if ok else value
    if not ok:
        raise InputError(where, f"{key} = {value!r}: expected {'a finite number' if want is float else 'a string' if want is str else want.__name__}")
    return value


def make_params(values: dict, where: str = "parameters"):
    """``(PipelineParams, part_meshes)`` from flat parameter values (unset ones keep their defaults).

    Parameters
    ----------
    values : dict
        ``{"gamma": 0.2, "target_faces": 2000, "lam": 0.02, "part_meshes": True, ...}``: any field
        of :class:`pipeline.params.PipelineParams`, :class:`nearrigid.SegmentParams` or
        :class:`nearrigid.refinement.params.RefineParams`, and ``part_meshes`` (also write one mesh
        per part). Dashes in names are read as underscores.
    where : str
        What to name in error messages (the manifest and item).

    Returns
    -------
    params : PipelineParams
    part_meshes : bool

    Raises
    ------
    pipeline.errors.InputError
        Unknown name, wrong type, non-finite number or a value the parameter records refuse.
    """
    import nearrigid
    from nearrigid import SegmentParams
    from nearrigid.refinement.params import RefineParams

    from ..errors import InputError
    from ..params import PipelineParams

    types = _param_types()
    groups = {"segment": {f.name for f in dataclasses.fields(SegmentParams)},
              "refinement": {f.name for f in dataclasses.fields(RefineParams)}}
    flat = {"segment": {}, "refinement": {}, "pipeline": {}, "part_meshes": {}}
    for raw, value in values.items():
        key = str(raw).replace("-", "_")
        if key not in types:
            raise InputError(where, f"unknown parameter {raw!r}; expected one of {', '.join(sorted(types))}")
        group = next((g for g, names in groups.items() if key in names), "part_meshes" if key == "part_meshes" else "pipeline")
        flat[group][key] = _checked(key, value, types[key], where)
    try:
        params = PipelineParams(segment=SegmentParams(**flat["segment"]), refinement=RefineParams(**flat["refinement"]),
                                **flat["pipeline"])
    except nearrigid.InputError as exc:
        raise InputError(where, str(exc)) from None
    return params, bool(flat["part_meshes"].get("part_meshes", False))


# ============================================================================== items


@dataclasses.dataclass(frozen=True)
class BatchItem:
    """One animation of a batch.

    Attributes
    ----------
    name : str
        Its result folder ``OUTROOT/<name>``: filesystem-safe, unique in the batch.
    inputs : tuple of str
        What :func:`pipeline.io.readers.read_animation` is given: one path or pattern, or several
        files (a ``.pc2`` and its mesh, a list of frames).
    reference : str or None
        The reference-pose mesh of a folder or file list (``segment --reference``).
    params : PipelineParams
    part_meshes : bool
        Also write ``parts/`` (``segment --part-meshes``).
    origin : str
        Where the item came from (command-line input or manifest entry), for messages.
    export : tuple or None
        ``(format, skin, fps)``: also write ``animation.FORMAT`` (glb, usd, fbx) and ``animation.FORMAT.export.json`` (``segment --export``).
    """

    name: str
    inputs: tuple
    reference: str | None
    params: object
    part_meshes: bool = False
    origin: str = ""
    export: tuple | None = None

    @property
    def read_arg(self):
        """``inputs`` the way ``read_animation`` takes them (one path, or a list)."""
        return self.inputs[0] if len(self.inputs) == 1 else list(self.inputs)

    @property
    def all_inputs(self) -> list[str]:
        """Every path the results are computed from (for the output-folder checks)."""
        return list(self.inputs) + ([self.reference] if self.reference else [])


def _safe_name(text: str) -> str:
    name = _UNSAFE.sub("_", text).lstrip(".-_") or "item"
    if len(name) > _MAX_NAME:
        name = name[:_MAX_NAME - 9] + "-" + hashlib.sha256(text.encode()).hexdigest()[:8]
    return name


_KNOWN_SUFFIXES = (".npz", ".pc2", ".obj", ".ply", ".off", ".stl", ".abc", ".usd", ".usda", ".usdc")


def _path_names(paths: list[str]) -> list[str]:
    """Names of ``paths`` from their path below their common folder (``a/x.npz``, ``b/x.npz`` -> ``a__x``, ``b__x``)."""
    parts = []
    for p in paths:
        q = Path(p)
        if any(c in q.name for c in "*?["):  # a pattern of frames: its folder is the animation
            q = q.parent
        parts.append(q.with_suffix("") if q.suffix.lower() in _KNOWN_SUFFIXES else q)
    root = Path(os.path.commonpath([str(q.parent) for q in parts]))
    return [_safe_name("__".join(q.relative_to(root).parts)) for q in parts]


def _assign_names(wanted: list[tuple[str, bool, str]]) -> list[str]:
    """Unique names from ``(name, explicit, key)``: ``key`` the resolved inputs, joined by NUL.

    Automatic names that collide (case-insensitively) are all replaced by their input's path below
    the colliding inputs' common folder (:func:`_path_names`), so an item's name depends on the
    inputs it shares a name with, never on the order; names that still collide, or an automatic
    name taken by a manifest ``name``, are refused naming both inputs.
    """
    from ..errors import InputError

    taken = {SUMMARY_NAME.lower(): "the batch summary"}
    out: list[str | None] = [None] * len(wanted)
    for i, (name, explicit, key) in enumerate(wanted):
        if explicit:
            if name.lower() in taken:
                raise InputError(name, "item name used twice (or reserved); names must be unique")
            taken[name.lower()] = key.split("\0")[0]
            out[i] = name
    groups: dict[str, list[int]] = {}
    for i, (name, explicit, _) in enumerate(wanted):
        if not explicit:
            groups.setdefault(name.lower(), []).append(i)
    for members in groups.values():
        paths = [wanted[i][2].split("\0")[0] for i in members]
        names = _path_names(paths) if len(members) > 1 else [wanted[members[0]][0]]
        for i, name, path in zip(members, names, paths):
            if name.lower() in taken:
                raise InputError(path, f"would have the result folder {name!r}, as {taken[name.lower()]}; name the "
                                       f"items in a manifest (name = \"...\")")
            taken[name.lower()] = path
            out[i] = name
    return out  # type: ignore[return-value]


# ------------------------------------------------------------------------------ manifest

MANIFEST_EXAMPLE = """\
# batch.toml: relative paths are relative to this file
[defaults]                 # any segment parameter, for every item
target_faces = 3000
gamma = 0.12
part_meshes = false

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
    from ..errors import InputError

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
        file / folder name), made filesystem-safe; colliding names are the inputs' paths below
        their common folder, or refused (see :func:`_assign_names`).

    Raises
    ------
    pipeline.errors.InputError
        A missing input, a folder tree without animations, a bad manifest or parameter.
    """
    from ..errors import InputError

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
        params, part_meshes = make_params(values, origin)
        real = tuple(os.path.realpath(f) for f in found)
        key = (real, os.path.realpath(reference) if reference else None, json.dumps(params.to_dict(), sort_keys=True),
               part_meshes)
        if key in seen:
            continue
        seen.add(key)
        items.append(BatchItem(name="", inputs=tuple(found), reference=reference, params=params, part_meshes=part_meshes,
                               origin=origin))
        wanted_names.append((wanted, explicit, "\0".join(real)))
    return [dataclasses.replace(it, name=n) for it, n in zip(items, _assign_names(wanted_names))]
