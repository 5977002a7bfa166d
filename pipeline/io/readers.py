"""Read meshes and animations from disk, keeping the files' vertex and face order exactly.

Formats
-------
``.obj``
    Own vectorised parser (Open3D's renumbers vertices). ``v x y z [w | r g b [a]]`` lines give
    the vertices (extra columns ignored), ``f`` lines the triangles in any of the ``a``, ``a/b``,
    ``a/b/c`` and ``a//c`` forms with 1-based or negative (relative) indices; ``#`` comments,
    ``\\r\\n`` line ends, leading blanks and every other statement (``vt``, ``vn``, ``o``, ``g``,
    ``usemtl`` ...) are allowed and ignored. Line continuations (``\\``) are not supported. A
    line that is no statement of the format (an uppercase ``V`` or ``F``, which Blender and
    trimesh skip; a keyword behind a zero-width or non-breaking space; ``v1 2 3``) is refused
    naming the line, never skipped: a lost vertex line would shift every later index.
    Frames of an animation whose text from the first ``f`` line on is the reference's (line ends
    aside) have the reference's faces; only their vertex lines are parsed.
``.ply``
    Own reader for ``ascii``, ``binary_little_endian`` and ``binary_big_endian``: the ``vertex``
    element's ``x y z`` (any other properties ignored) and the ``face`` element's one list
    property (``vertex_indices``), in file order.
``.off``
    Own reader (``OFF``, ``COFF``, ``NOFF``, ``CNOFF``, ``STOFF`` headers; extra columns such as
    colours ignored; ``#`` comments allowed). 0-based indices as the format says.
``.stl``
    Binary or ASCII. STL stores three corners per triangle and no shared vertices: corners with
    exactly equal coordinates (``-0.0`` equal to ``0.0``) are merged into one vertex, and vertices
    are numbered in order of first appearance (facet by facet, corner by corner), so the result
    is deterministic. Every further STL frame of an animation whose reference is an STL reuses
    the reference's merge, so a pose where two unrelated corners happen to coincide still has
    the reference's vertices; corners shared in the reference must stay together in each frame.
``.npz``
    ``frames (T, V, 3)`` and ``faces (F, 3)`` arrays, optional ``frame_names (T,)`` strings;
    ``frames[0]`` is the reference pose (what :func:`pipeline.io.writers.write_animation` writes).
    Uncompressed members are read straight from the file (no copy through the zip reader), their
    CRC-32 checked; each member's header is checked against the bytes it holds before anything is
    allocated; object (pickled) arrays are refused.
``.pc2``
    A point cache (``POINTCACHE2``) plus one mesh giving the connectivity, passed together as
    ``read_animation(["anim.pc2", "mesh.obj"])`` (or ``read_animation("anim.pc2",
    reference="mesh.obj")``). The mesh's own positions are frame 0, the reference pose; the
    cache's samples follow as frames 1..S.
``.abc``, ``.usd``, ``.usda``, ``.usdc``, ``.usdz``
    One animated polygon mesh of an Alembic or USD cache (``mesh=`` picks one of several), in
    world space, every sample in order: :mod:`pipeline.io.cache_reader` (needs the ``alembic``
    or ``usd`` extra).

Text formats (OBJ, OFF, ASCII PLY and STL, a PLY header) may start with a UTF-8 byte-order mark
and end their lines with ``\\n``, ``\\r\\n`` or a lone ``\\r`` (mixed too); NUL and other control
bytes (tab aside) and UTF-16 text are refused with their line.

Every problem with a file raises :class:`pipeline.errors.InputError` naming the file (and the
line for text formats) and saying what was expected and what was found.

The parsers are in :mod:`pipeline.io.mesh_formats` (on :mod:`pipeline.io.text_scan`), ``.npz`` and
``.pc2`` in :mod:`pipeline.io.animation_files`, the forked reading of frame files in
:mod:`pipeline.io.parallel_read`; this module finds the files, orders the frames and puts them together.
"""

from __future__ import annotations

import glob
import logging
import os
import re
import sys
import time
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from . import mesh_formats
from ..animation import Animation
from .cache_reader import CACHE_EXTENSIONS, read_cache
from .animation_files import _read_npz, _read_pc2_animation, read_pc2  # noqa: F401 - read_pc2 is public here
from ..errors import InputError, regular_file
from .mesh_formats import ANIMATION_EXTENSIONS, MESH_EXTENSIONS, _read_mesh_file
from .parallel_read import _read_frames_forked, _reader_processes, _shared_array

log = logging.getLogger(__name__)

Progress = Callable[[int, int], None]

_GLOB_CHARS = re.compile(r"[*?\[]")


def read_mesh(path) -> tuple[np.ndarray, np.ndarray]:
    """Read one triangle mesh, keeping the file's vertex and face order.

    Parameters
    ----------
    path : str or os.PathLike
        An ``.obj``, ``.ply``, ``.off`` or ``.stl`` file.

    Returns
    -------
    V : (n, 3) float64
    F : (m, 3) int64
        0-based.

    Raises
    ------
    InputError
        Naming the file (and line) and the problem: missing or empty file, a number cut off or
        not a number, NaN/inf coordinates, a non-triangle face, an index out of range, an
        unknown extension.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file")
    m = _read_mesh_file(regular_file(path, "a mesh"))
    return m.V, m.F


# ----------------------------------------------------------------------------------------------
# Collecting and ordering frame files
# ----------------------------------------------------------------------------------------------

def natural_key(path) -> tuple:
    """Sort key putting ``2.obj`` before ``10.obj``: digit runs compare as numbers."""
    name = Path(path).name
    parts = re.split(r"(\d+)", name.lower())
    return tuple((int(p), "") if i % 2 else (-1, p) for i, p in enumerate(parts)), name


def natural_sorted(paths: Iterable) -> list[Path]:
    """Paths in natural order (see :func:`natural_key`)."""
    return sorted((Path(p) for p in paths), key=natural_key)


def _folder_meshes(folder: Path) -> list[Path]:
    try:
        entries = [p for p in folder.iterdir() if not p.name.startswith(".")]
    except OSError as exc:
        raise InputError(folder, f"cannot list folder ({exc.strerror or exc})") from None
    files = [p for p in entries if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS]
    if not files:
        others = sum(1 for p in entries if p.is_file())
        raise InputError(folder, f"no mesh files ({', '.join(MESH_EXTENSIONS)}) in this folder"
                                 + (f" ({others} other files)" if others else " (it is empty)"))
    return natural_sorted(files)


def expand_inputs(inputs) -> tuple[list[Path], str, Path | None]:
    """Files named by ``inputs``, the source description, and the folder if one was given."""
    if isinstance(inputs, (str, os.PathLike)):
        items = [inputs]
    else:
        items = list(inputs)
        if not items:
            raise InputError("<inputs>", "no input files given")
    files: list[Path] = []
    folder = None
    for item in items:
        p = Path(item)
        if p.is_dir():
            if folder is not None:  # two folders are two clips (pipeline.io.clips), never one list
                raise InputError(p, f"a second folder after {folder}: a folder is one animation; "
                                    f"give several clips to `segment` as one INPUT each")
            files += _folder_meshes(p)
            folder = p
        elif p.exists():
            files.append(regular_file(p))
        elif _GLOB_CHARS.search(str(item)):
            hits = [Path(h) for h in glob.glob(str(item)) if Path(h).is_file()]
            known = [h for h in hits if h.suffix.lower() in MESH_EXTENSIONS + ANIMATION_EXTENSIONS + CACHE_EXTENSIONS]
            if not known:
                raise InputError(item, "no mesh files match this pattern"
                                       + (f" ({len(hits)} other files do)" if hits else ""))
            files += natural_sorted(known)
        else:
            raise InputError(p, "no such file or folder")
    seen, unique = set(), []
    for f in files:
        key = os.path.realpath(f)
        if key not in seen:
            seen.add(key)
            unique.append(f)
    source = str(items[0]) if len(items) == 1 else f"{items[0]} ... ({len(unique)} files)"
    return unique, source, folder


def resolve_reference(reference, folder: Path | None) -> Path:
    """The reference-pose file: ``reference`` as given, else looked up inside the input ``folder``."""
    rp = Path(reference)
    if not rp.exists() and folder is not None and (folder / rp).exists():
        rp = folder / rp
    if not rp.exists():
        raise InputError(rp, "reference mesh not found")
    if not rp.is_file() or rp.suffix.lower() not in MESH_EXTENSIONS:
        raise InputError(rp, f"the reference must be a mesh file ({', '.join(MESH_EXTENSIONS)})")
    return rp


def order_frames(files: Sequence, reference=None) -> list[Path]:
    """Put the reference pose first and the other frames after it in natural order.

    Parameters
    ----------
    files : sequence of paths
        Per-frame mesh files.
    reference : path, optional
        Explicit reference; if it is not among ``files`` it is added in front.

    Returns
    -------
    list of Path
        Reference first. Without ``reference``: the one file whose name contains ``reference``
        (case-insensitive), else the one file with no digit in its stem (``horse-gallop.obj``
        among ``0001.obj``...), else the first in natural order.
    """
    files = natural_sorted(files)
    if reference is not None:
        rp = Path(reference)
        real = os.path.realpath(rp)
        rest = [f for f in files if os.path.realpath(f) != real]
        return [rp] + rest
    named = [f for f in files if "reference" in f.stem.lower()]
    if len(named) > 1:
        raise InputError(named[0].parent, f"several files look like the reference pose "
                                          f"({', '.join(f.name for f in named[:4])}); say which one with reference=")
    if not named:
        named = [f for f in files if not re.search(r"\d", f.stem)]
        if len(named) != 1:
            named = files[:1]
    ref = named[0]
    return [ref] + [f for f in files if f is not ref]


def _frame_names(files: Sequence[Path]) -> list[str]:
    stems = [f.stem for f in files]
    if len(set(stems)) == len(stems):
        return stems
    return [f.name for f in files]


def read_animation(inputs, reference=None, progress: Progress | None = None,
                   workers: int | None = None, mesh: str | None = None) -> Animation:
    """Read an animation: per-frame meshes (folder, glob or list), an ``.npz``, or ``.pc2`` + mesh.

    Parameters
    ----------
    inputs : path, glob pattern, or sequence of them
        A folder of per-frame ``.obj/.ply/.off/.stl`` files (other files are ignored), a glob
        such as ``"run/frame_*.obj"``, a list of mesh files, one ``.npz`` file, or a ``.pc2``
        point cache together with its mesh (``["anim.pc2", "mesh.obj"]``). A single mesh file
        gives a one-frame animation.
    reference : path, optional
        The reference-pose mesh. For per-frame meshes it overrides the automatic choice (see
        :func:`order_frames`; a bare file name is looked up in the input folder); for a ``.pc2``
        it may name the connectivity mesh. Not allowed with ``.npz`` (frame 0 is the reference).
    progress : callable ``progress(i, n)``, optional
        Called after each frame file is read, ``i = 1..n``; see :func:`stderr_progress`.
    workers : int, optional
        Processes parsing the frame files at once, this one included: ``workers - 1`` are
        forked (Linux only; elsewhere every file is read here). ``1``: read them all here, one
        after the other. Default: one per usable CPU (at most 8) when the frames are worth it
        (at least 4 files and 4 MB besides the reference), the caller is the main thread
        alone and not itself a pool's worker; else ``1``. The result is the same either way,
        bit for bit, and so is the error for a bad file (forked, ``frames`` is an anonymous
        shared mapping the readers wrote into; no other process maps it afterwards).
    mesh : str, optional
        For an ``.abc`` or ``.usd*`` cache: the path of the mesh to read inside it (default: the
        only mesh, else the only animated one); see :func:`pipeline.io.cache_reader.read_cache`.

    Returns
    -------
    Animation
        ``frames[0]`` the reference pose, the other frames in natural file order; frame names
        are the file stems. Vertex and face order are exactly the files'.

    Raises
    ------
    InputError
        Naming the file and the problem (see the module notes), including a frame whose vertex
        count or faces differ from the reference's.
    """
    files, source, folder = expand_inputs(inputs)
    ref_path = resolve_reference(reference, folder) if reference is not None else None
    exts = [f.suffix.lower() for f in files]
    known = MESH_EXTENSIONS + ANIMATION_EXTENSIONS + CACHE_EXTENSIONS
    for f, e in zip(files, exts):
        if e not in known:
            raise InputError(f, f"unknown extension {f.suffix!r}; expected one of {', '.join(known)}")
    caches = [f for f, e in zip(files, exts) if e in CACHE_EXTENSIONS]
    if caches:
        if len(files) != 1 or ref_path is not None:
            raise InputError(caches[0], "an Alembic or USD cache holds a whole animation (its first sample "
                                        "is the reference); give it alone, without a reference")
        return read_cache(files[0], mesh=mesh, progress=progress)
    if mesh is not None:
        raise InputError(files[0], f"--mesh {mesh} picks a mesh inside an .abc or .usd file; this input is none")
    if ".npz" in exts:
        if len(files) != 1 or ref_path is not None:
            raise InputError(files[exts.index(".npz")], "an .npz holds a whole animation (frame 0 is the "
                                                        "reference); give it alone, without reference=")
        anim = _read_npz(files[0])
        if progress is not None:
            progress(anim.n_frames, anim.n_frames)
        return anim
    if ".pc2" in exts:
        pc2s = [f for f, e in zip(files, exts) if e == ".pc2"]
        meshes = [f for f, e in zip(files, exts) if e != ".pc2"] + ([ref_path] if ref_path is not None else [])
        if len(pc2s) != 1 or len(meshes) != 1:
            raise InputError(pc2s[0], f"a .pc2 point cache needs exactly one mesh for its connectivity, "
                                      f"e.g. ['anim.pc2', 'mesh.obj']; got {len(pc2s)} caches and {len(meshes)} meshes")
        return _read_pc2_animation(pc2s[0], meshes[0], progress)

    files = order_frames(files, ref_path)
    T = len(files)
    t0 = time.perf_counter()
    ref = _read_mesh_file(files[0], reference=True)
    procs = _reader_processes(workers, files[1:])
    frames = _shared_array((T,) + ref.V.shape) if procs > 1 else np.empty((T,) + ref.V.shape, dtype=np.float64)
    frames[0] = ref.V
    if progress is not None:
        progress(1, T)

    def read_frame(t: int) -> np.ndarray:
        # Looked up in mesh_formats at each call, so replacing it there reaches the forked readers too.
        return mesh_formats._frame_positions(ref, files[t])

    if procs > 1:
        _read_frames_forked(read_frame, frames, progress, procs)
    else:
        for t in range(1, T):
            frames[t] = read_frame(t)
            if progress is not None:
                progress(t + 1, T)
    log.info("read %d frames of %d vertices from %s in %.2f s%s", T, ref.V.shape[0], source,
             time.perf_counter() - t0, f" ({procs} processes)" if procs > 1 else "")
    return Animation(frames, ref.F, _frame_names(files), source)


def stderr_progress(label: str = "reading", stream=None, width: int = 30, min_interval: float = 0.1) -> Progress:
    """A ``progress(i, n)`` callable drawing a one-line bar on stderr (for the CLI to inject).

    Redraws at most every ``min_interval`` seconds and always at ``i == n``, where it ends the
    line. Nothing is drawn when the stream is not a terminal, except the final line.
    """
    stream = sys.stderr if stream is None else stream
    state = {"last": 0.0}

    def draw(i: int, n: int) -> None:
        now = time.monotonic()
        done = i >= n
        if not done and (now - state["last"] < min_interval or not getattr(stream, "isatty", lambda: False)()):
            return
        state["last"] = now
        filled = int(width * i / max(n, 1))
        stream.write(f"\r{label} [{'#' * filled}{'.' * (width - filled)}] {i}/{n}" + ("\n" if done else ""))
        stream.flush()

    return draw
