"""Write results atomically: a reader never sees a half-written file.

Every writer goes through :func:`atomic_open` (:func:`pipeline.io.atomic.atomic_file`): the data
goes to a locked temporary file ``NAME.tmp-PID-HEX`` next to the target (same folder, so the same
file system), is flushed and ``fsync``-ed, and only then ``os.replace``-d onto the target name; on
any error the temporary file is removed and the target is left as it was (absent, or its old
complete content). Inputs are never modified. Missing
parent folders are created. Output problems (disk full, no permission) raise ``OSError``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
from pathlib import Path

import numpy as np

from nearrigid import validate as _validate

from ..errors import InputError
from .atomic import atomic_file, fsync_dir
from .readers import order_frames

log = logging.getLogger(__name__)

#: Every file writer below goes through this one (see :mod:`pipeline.io.atomic`).
atomic_open = atomic_file



def atomic_write_text(path, text: str) -> Path:
    """Write ``text`` (UTF-8, ``\\n`` line ends) to ``path`` atomically. Returns the path."""
    with atomic_open(path, "w") as f:
        f.write(text)
    return Path(path)


def write_npy(path, array) -> Path:
    """Save one array as ``.npy`` (no pickles) atomically."""
    arr = np.asarray(array)
    with atomic_open(path, "wb") as f:
        np.save(f, arr, allow_pickle=False)
    return Path(path)


def write_npz(path, arrays: dict, compress: bool = False) -> Path:
    """Save named arrays as ``.npz`` (no pickles) atomically.

    Parameters
    ----------
    path : str or os.PathLike
    arrays : dict of str to array_like
    compress : bool
        Deflate the members (smaller, several times slower to write).
    """
    arrs = {str(k): np.asarray(v) for k, v in arrays.items()}
    for k, v in arrs.items():
        if v.dtype == object:
            raise ValueError(f"write_npz: array {k!r} has dtype object; only plain numeric/string arrays are written")
    save = np.savez_compressed if compress else np.savez
    with atomic_open(path, "wb") as f:
        save(f, **arrs)
    return Path(path)


def _jsonable(obj):
    """numpy scalars/arrays and paths to plain JSON values; NaN and inf become ``null``."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if obj is None or isinstance(obj, str):
        return obj
    raise TypeError(f"write_json: cannot serialise {type(obj).__name__}")


def write_json(path, obj, indent: int = 2) -> Path:
    """Write ``obj`` as JSON atomically (keys in insertion order, a final newline).

    numpy scalars and arrays become numbers and lists, paths strings; non-finite floats become
    ``null`` so the file is strict JSON.
    """
    text = json.dumps(_jsonable(obj), indent=indent, ensure_ascii=False, allow_nan=False)
    return atomic_write_text(path, text + "\n")


def write_labels_txt(path, labels) -> Path:
    """Write one integer label per line, in face order (``labels (m,)`` int)."""
    lab = np.asarray(labels)
    if lab.ndim != 1 or not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"labels: expected a 1-D integer array, got shape {lab.shape} dtype {lab.dtype}")
    if lab.size and not -2 ** 62 <= int(lab.min()) <= int(lab.max()) <= 2 ** 62:
        return atomic_write_text(path, "".join(f"{v}\n" for v in lab.tolist()))
    with atomic_open(path, "wb") as f:
        f.write(_decimal_lines(lab.astype(np.int64)))
    return Path(path)


def _decimal_lines(values: np.ndarray) -> bytes:
    """``"".join(f"{v}\\n" for v in values)`` as ASCII bytes, digit by digit over the array.

    1M labels in milliseconds instead of 0.7 s of Python string formatting. ``values`` int64
    within ``±2^62`` (no overflow in ``abs`` or the powers of ten).
    """
    neg = values < 0
    mag = np.abs(values)
    digits = np.ones(len(values), dtype=np.int64)
    power = 10
    while len(values) and power <= int(mag.max()):
        digits += mag >= power
        power *= 10
    end = np.cumsum(digits + neg + 1)
    out = np.empty(int(end[-1]) if len(values) else 0, dtype=np.uint8)
    out[end - 1] = ord("\n")
    out[(end - digits - neg - 1)[neg]] = ord("-")
    at = end - 2
    for j in range(int(digits.max()) if len(values) else 0):  # the last digit first
        live = digits > j
        out[at[live]] = ord("0") + mag[live] % 10
        mag //= 10
        at -= 1
    return out.tobytes()


def _colors_u8(colors, count: int, name: str) -> np.ndarray:
    c = np.asarray(colors)
    if c.ndim != 2 or c.shape[0] != count or c.shape[1] not in (3, 4):
        raise ValueError(f"{name}: expected shape ({count}, 3) or ({count}, 4), got {c.shape}")
    if c.dtype == np.uint8:
        return np.ascontiguousarray(c)
    if np.issubdtype(c.dtype, np.floating):
        if not np.all(np.isfinite(c)) or c.min() < 0 or c.max() > 1:
            raise ValueError(f"{name}: float colours must be finite and in [0, 1]")
        return np.round(c * 255).astype(np.uint8)
    if np.issubdtype(c.dtype, np.integer):
        if c.min() < 0 or c.max() > 255:
            raise ValueError(f"{name}: integer colours must be in [0, 255]")
        return c.astype(np.uint8)
    raise ValueError(f"{name}: expected uint8 or float colours, got dtype {c.dtype}")


def write_ply(path, V, F, face_colors=None, vertex_colors=None, double: bool | None = None) -> Path:
    """Write a binary little-endian PLY with the given vertex and face order.

    Parameters
    ----------
    path : str or os.PathLike
    V : (n, 3) float64
    F : (m, 3) int64
    face_colors : (m, 3) or (m, 4), optional
        Per-face colour, written as ``red green blue [alpha]`` uchar properties of the ``face``
        element (MeshLab shows them). ``uint8``, or floats in ``[0, 1]``.
    vertex_colors : (n, 3) or (n, 4), optional
        Per-vertex colour, written as uchar properties of the ``vertex`` element (what Open3D
        and most viewers read).
    double : bool, optional
        Write coordinates as ``double`` (exact) instead of ``float`` (smaller, read everywhere).
        Default: ``float`` unless a coordinate is outside float32's normal range (beyond
        3.4e38, or non-zero below 1.2e-38), where ``float`` would write inf or lose the digits.

    Notes
    -----
    Vertices are never split or reordered, so per-face colours cannot be turned into vertex
    colours here; a caller that wants both passes both (e.g. each vertex coloured by one of its
    faces). Faces are ``property list uchar int vertex_indices``.
    """
    V = _validate.as_vertices(V, name="V")
    F = _validate.as_faces(F, V.shape[0], name="F")
    n, m = V.shape[0], F.shape[0]
    if double is None:
        f32 = np.finfo(np.float32)
        mag = np.abs(V)
        double = bool(mag.max(initial=0.0) > f32.max or np.any((mag > 0) & (mag < f32.tiny)))
    vfields = [("x", "<f8" if double else "<f4"), ("y", "<f8" if double else "<f4"), ("z", "<f8" if double else "<f4")]
    header = ["ply", "format binary_little_endian 1.0", "comment written by nearrigid",
              f"element vertex {n}"]
    header += [f"property {'double' if double else 'float'} {a}" for a in "xyz"]
    vc = _colors_u8(vertex_colors, n, "vertex_colors") if vertex_colors is not None else None
    fc = _colors_u8(face_colors, m, "face_colors") if face_colors is not None else None
    channels = ("red", "green", "blue", "alpha")
    if vc is not None:
        vfields += [(ch, "u1") for ch in channels[:vc.shape[1]]]
        header += [f"property uchar {ch}" for ch in channels[:vc.shape[1]]]
    header += [f"element face {m}", "property list uchar int vertex_indices"]
    ffields = [("n", "u1"), ("idx", "<i4", (3,))]
    if fc is not None:
        ffields += [(ch, "u1") for ch in channels[:fc.shape[1]]]
        header += [f"property uchar {ch}" for ch in channels[:fc.shape[1]]]
    header.append("end_header")
    if n > np.iinfo(np.int32).max:
        raise ValueError("write_ply: more vertices than int32 indices can address")

    vrec = np.empty(n, dtype=np.dtype(vfields))
    for j, a in enumerate("xyz"):
        vrec[a] = V[:, j]
    frec = np.empty(m, dtype=np.dtype(ffields))
    frec["n"] = 3
    frec["idx"] = F
    for rec, col in ((vrec, vc), (frec, fc)):
        if col is not None:
            for j in range(col.shape[1]):
                rec[channels[j]] = col[:, j]
    with atomic_open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vrec.tobytes())
        f.write(frec.tobytes())
    return Path(path)


def _obj_vertex_text(V: np.ndarray, precision) -> str:
    # One C-level %-format over the whole array; repr gives the shortest text that reads back
    # bit-exactly.
    fmt = "v %r %r %r\n" if precision is None else f"v %.{int(precision)}g %.{int(precision)}g %.{int(precision)}g\n"
    return (fmt * V.shape[0]) % tuple(V.ravel().tolist())


def _obj_face_text(F: np.ndarray) -> str:
    return ("f %d %d %d\n" * F.shape[0]) % tuple((F + 1).ravel().tolist())


def write_obj(path, V, F, precision: int | None = None, header: str | None = None) -> Path:
    """Write a triangle mesh as OBJ (1-based ``f a b c``), keeping vertex and face order.

    Parameters
    ----------
    path : str or os.PathLike
    V : (n, 3) float64
    F : (m, 3) int64
    precision : int, optional
        Significant digits; default the shortest text that reads back exactly.
    header : str, optional
        A comment written first (each line prefixed with ``# ``).
    """
    V = _validate.as_vertices(V, name="V")
    F = _validate.as_faces(F, V.shape[0], name="F")
    text = _obj_vertex_text(V, precision) + _obj_face_text(F)
    if header:
        text = "".join(f"# {line}\n" for line in header.splitlines()) + text
    return atomic_write_text(path, text)


_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]")


def write_animation(out, frames, faces, names=None, fmt: str = "obj") -> list[Path]:
    """Write an animation as a folder of OBJ files or one ``.npz``.

    Parameters
    ----------
    out : str or os.PathLike
        The folder (created if needed). With ``fmt="npz"`` a path ending in ``.npz`` is the file
        itself; otherwise the file is ``out/animation.npz``.
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose.
    faces : (m, 3) int64
    names : sequence of str, optional
        One name per frame, used for the OBJ file names (unsafe characters become ``_``) and
        stored as ``frame_names`` in the npz; default ``0000, 0001, ...``.
    fmt : {"obj", "npz"}

    Returns
    -------
    list of Path
        The files written.

    Notes
    -----
    Each file is written atomically; a failure part way through an OBJ folder leaves the
    complete frames written so far and no partial file. :func:`pipeline.io.readers.read_animation`
    reads either form back with ``frames[0]`` first as long as its reference rule picks
    ``names[0]`` (a warning is logged when it would not; pass ``reference=`` then).
    """
    X = _validate.as_frames(frames, name="frames", min_frames=1)
    F = _validate.as_faces(faces, X.shape[1], name="faces")
    T = X.shape[0]
    names = [f"{t:04d}" for t in range(T)] if names is None else [str(s) for s in names]
    if len(names) != T:
        raise ValueError(f"names: expected {T} names (one per frame), got {len(names)}")
    out = Path(out)
    if fmt == "npz":
        target = out if out.suffix.lower() == ".npz" else out / "animation.npz"
        return [write_npz(target, {"frames": X, "faces": F, "frame_names": np.array(names, dtype=str)})]
    if fmt != "obj":
        raise ValueError(f"fmt: expected 'obj' or 'npz', got {fmt!r}")
    files = [_UNSAFE.sub("_", s) or f"{t:04d}" for t, s in enumerate(names)]
    lowered = [s.lower() for s in files]
    if len(set(lowered)) != T:
        dup = next(s for s in files if lowered.count(s.lower()) > 1)
        raise ValueError(f"names: frame file names must be unique, {dup!r} appears more than once")
    paths = [out / f"{s}.obj" for s in files]
    try:
        picked = order_frames(paths)[0]
    except InputError:  # several names contain "reference"
        picked = None
    if picked != paths[0]:
        log.warning("reading %s back needs reference=%s: the automatic rule would pick another file",
                    out, paths[0].name)
    face_text = _obj_face_text(F)
    for t, p in enumerate(paths):
        atomic_write_text(p, _obj_vertex_text(X[t], None) + face_text)
    return paths
