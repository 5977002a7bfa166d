"""Read an animated mesh from an Alembic (``.abc``) or USD (``.usd/.usda/.usdc/.usdz``) cache.

:func:`read_cache` checks that the library is installed (the ``alembic`` / ``usd`` extras), then
runs :mod:`pipeline.io.cache_child` in a child process that opens the file with it and streams
the chosen mesh sample by sample (world space, every sample in order, the file's vertex order);
frames land straight in one ``(T, n, 3)`` float64 array, so memory is O(V T) and no Python loop
runs over vertices. Only triangles are read, refused otherwise as the OBJ reader refuses them
(:func:`pipeline.io.text_scan.non_triangle_problem`); a clockwise file (Alembic; USD
``leftHanded``) has each triangle turned round to our counter-clockwise order.

Everything that goes wrong is one :class:`pipeline.errors.InputError` naming the file: a wrong
header, an archive the library rejects (its C++ messages stay in the child's captured stderr), no
mesh or several and no ``mesh=``, a topology change (naming the sample), and a crash of the
library itself (the child's exit status).
"""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import re
import select
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..animation import Animation
from ..errors import InputError, regular_file
from .text_scan import _BOM, _clean_text, _line_of, _read_bytes, non_triangle_problem

log = logging.getLogger(__name__)

#: Suffixes read here, and the library and extra each needs.
CACHE_EXTENSIONS = (".abc", ".usd", ".usda", ".usdc", ".usdz")
_LIBRARY = {"abc": ("alembic3d", "alembic"), "usd": ("pxr", "usd")}
_LEN = struct.Struct("<Q")
#: Seconds the reading child may send nothing before it is taken to hang on a damaged file and is
#: stopped (opening a stage or reading one sample of a million points takes a few seconds at most).
STALL_SECONDS = 300.0


def _kind(path: Path) -> str:
    return "abc" if path.suffix.lower() == ".abc" else "usd"


def _check_usd_text(path: Path) -> None:
    """A text layer (``.usda``, or ``.usd`` starting ``#usda``) refused before the child if USD's parser would
    fail on bytes it does not say: a byte-order mark, CR-only line ends, NUL or other control bytes.

    The parser's own message names neither the cause nor the line ("Failed to open layer").
    """
    with open(path, "rb") as f:
        head = f.read(8)
    if head.startswith(_BOM + b"#usda"):
        raise InputError(path, "starts with a UTF-8 byte-order mark, which USD's text reader does not accept "
                               "(remove the first 3 bytes)")
    if not head.startswith(b"#usda"):
        return
    data = _read_bytes(path)
    if _clean_text(path, data) is not data:  # lone CRs (no BOM here): nothing else is changed
        line = _line_of(data, re.search(rb"\r(?!\n)", data).start())
        raise InputError(path, f"line {line}: CR-only (classic Mac) line ends, which USD's text reader does not "
                               f"accept; convert them to LF")


def _require_library(path: Path, kind: str) -> None:
    """Raise InputError when ``import`` of the kind's library would fail; nothing is imported here.

    Found, not imported: alembic3d alone adds about 50 MB to this process, and only the child
    needs it. A ``None`` in ``sys.modules`` (how ``import`` is told to fail) counts as missing.
    """
    module, extra = _LIBRARY[kind]
    try:
        found = sys.modules[module] is not None if module in sys.modules else importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        found = False
    if not found:
        raise InputError(path, f"reading {path.suffix.lower()} needs the {extra} extra: pip install 'nearrigid[{extra}]'")


def _read_exact(stream, buf: memoryview) -> int:
    """Fill ``buf`` from the child's unbuffered pipe; bytes read (fewer at EOF). Raises _Stalled."""
    got = 0
    while got < buf.nbytes:
        if not select.select([stream], [], [], STALL_SECONDS)[0]:
            raise _Stalled()
        n = stream.readinto(buf[got:])
        if not n:
            break
        got += n
    return got


def _record(stream, expect: bytes, into: np.ndarray | None = None):
    """The next record: its JSON (``H``) or filled ``into``; an ``E`` raises; a short read returns None."""
    head = bytearray(1 + _LEN.size)
    if _read_exact(stream, memoryview(head)) < len(head):
        return None
    tag, size = bytes(head[:1]), _LEN.unpack(head[1:])[0]
    if tag in (b"H", b"E"):
        payload = bytearray(size)
        if _read_exact(stream, memoryview(payload)) < size:
            return None
        obj = json.loads(payload)
        if tag == b"E":
            raise _ChildProblem(obj["problem"])
        return obj if tag == expect else None
    if tag != expect or into is None or size != into.nbytes:
        return None
    return into if _read_exact(stream, memoryview(into).cast("B")) == size else None


class _ChildProblem(Exception):
    pass


class _Stalled(Exception):
    pass


def _child_env() -> dict:
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["OPENBLAS_NUM_THREADS"] = env["OMP_NUM_THREADS"] = "1"  # the child's matrix products are small
    return env


def _crash_problem(proc, err) -> str:
    err.seek(0)
    lines = [ln.strip() for ln in err.read().decode(errors="replace").splitlines() if ln.strip()]
    code = proc.returncode
    how = f"crashed (signal {-code})" if code < 0 else f"stopped (exit status {code})"
    last = f"; its last message: {lines[-1][:200]}" if lines else ""
    return f"the reader {how} before the end of the file; is it cut off or corrupted?{last}"


def _receive(path: Path, proc, progress):
    """Header, faces and frames from the child's stdout; raises InputError on any problem."""
    out = proc.stdout
    head = _record(out, b"H")
    if head is None:
        return None
    counts = _record(out, b"C", np.empty(head["counts"], dtype="<i4"))
    indices = _record(out, b"I", np.empty(head["indices"], dtype="<i4"))
    if counts is None or indices is None:
        return None
    T, n = len(head["times"]), int(head["n"])
    frames = np.empty((T, n, 3), dtype=np.float64)
    for t in range(T):
        if _record(out, b"P", frames[t]) is None:
            return None
        if progress is not None:
            progress(t + 1, T)
    return head, counts, indices, frames


def _child_command(kind: str, path: Path, mesh: str | None) -> list[str]:
    return [sys.executable, "-m", "pipeline.io.cache_child", kind, str(path), mesh or ""]


def _stream(path: Path, kind: str, mesh: str | None, progress):
    cmd = _child_command(kind, path, mesh)
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL,
                                env=_child_env(), bufsize=0)
        got = problem = None
        try:
            got = _receive(path, proc, progress)
        except _ChildProblem as exc:
            problem = str(exc)
        except _Stalled:
            problem = f"the reader sent nothing for {STALL_SECONDS:g} s and was stopped; is the file damaged?"
        finally:
            proc.stdout.close()
            if got is None:  # a problem, a crash, or our own interruption: the child's work is over
                proc.kill()
            proc.wait()
        if problem is not None:
            raise InputError(path, problem)
        if got is None:
            raise InputError(path, _crash_problem(proc, err))
    return got


def _triangles(path: Path, counts: np.ndarray, indices: np.ndarray, clockwise: bool) -> np.ndarray:
    """``(m, 3)`` int64 faces from polygon counts and corners; counter-clockwise."""
    wrong = counts != 3
    if wrong.any():
        k = int(np.argmax(wrong))
        raise InputError(path, f"polygon {k} has {non_triangle_problem(int(counts[k]))}")
    if indices.size != counts.size * 3:
        raise InputError(path, f"{counts.size} triangles need {3 * counts.size} corner indices, the file has "
                               f"{indices.size} (file cut off or corrupted?)")
    F = indices.reshape(-1, 3).astype(np.int64)
    # Reversing a clockwise polygon's corners is the file's own order read backwards: a, b, c -> c, b, a.
    return np.ascontiguousarray(F[:, ::-1] if clockwise else F)


def cache_summary(meta: dict) -> str:
    """One line about a cache's mesh for ``nearrigid info``: format, mesh, samples, fps, up axis, units."""
    stamps = meta.get("time_codes") or meta.get("frames") or meta.get("times") or []
    span = f"{stamps[0]:g}..{stamps[-1]:g}" if stamps and None not in stamps else "one pose"
    fps = f"{meta['fps']:g} fps" if meta.get("fps") else "no frame rate"
    unit = f", {meta['meters_per_unit']:g} m per unit" if meta.get("meters_per_unit") else ""
    return f"{meta.get('format')} mesh {meta.get('mesh')}: {len(stamps) or 1} samples ({span}), {fps}, {meta.get('up_axis')} up{unit}"


def read_cache(path, mesh: str | None = None, progress=None) -> Animation:
    """Read one animated polygon mesh of an Alembic or USD file as an :class:`Animation`.

    Parameters
    ----------
    path : str or os.PathLike
        An ``.abc`` (Ogawa) or ``.usd/.usda/.usdc/.usdz`` file.
    mesh : str, optional
        The mesh's path inside the file (``/root/horse/horse``); default: the only mesh, else
        the only animated one.
    progress : callable ``progress(i, n)``, optional
        Called after each sample arrives.

    Returns
    -------
    Animation
        ``frames (T, n, 3)``: every sample in world space, in time order (``frames[0]`` is the
        first sample, the reference pose); ``faces (m, 3)`` counter-clockwise, in the file's
        order; ``frame_names`` the frame numbers (time codes for USD); ``metadata``: format,
        mesh, times or time codes, fps, up axis, metres per unit (see
        :mod:`pipeline.io.alembic_cache`, :mod:`pipeline.io.usd_cache`).

    Raises
    ------
    InputError
        Naming the file: see the module notes.
    """
    path = Path(path)
    kind = _kind(path)
    if regular_file(path).stat().st_size == 0:
        raise InputError(path, "empty file")
    _require_library(path, kind)
    if path.suffix.lower() in (".usda", ".usd"):
        _check_usd_text(path)
    t0 = time.perf_counter()
    head, counts, indices, frames = _stream(path, kind, mesh, progress)
    meta = head["meta"]
    F = _triangles(path, counts, indices, meta.get("winding") == "clockwise")
    stamps = meta.get("frames") or meta.get("time_codes") or []
    names = [f"{x:g}" for x in stamps] if None not in stamps else []
    if len(names) != frames.shape[0] or len(set(names)) != len(names):
        names = [f"{t:04d}" for t in range(frames.shape[0])]
    try:
        anim = Animation(frames, F, names, str(path), metadata=meta)
    except InputError:
        raise
    except ValueError as exc:  # nearrigid.InputError: NaN points, an index out of range ...
        raise InputError(path, f"{meta.get('mesh')}: {exc}") from None
    log.info("read %d samples of %d points (%s) from %s in %.2f s", anim.n_frames, anim.n_vertices,
             meta.get("mesh"), path, time.perf_counter() - t0)
    return anim
