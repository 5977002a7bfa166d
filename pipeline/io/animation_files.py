"""Whole-animation files: ``.npz`` archives and ``.pc2`` point caches.

Apart from :mod:`pipeline.io.mesh_formats` because each holds every frame in one binary file (no
text to scan, no frame files to match up); a ``.pc2`` takes its connectivity and reference pose
from one mesh file read there.
"""

from __future__ import annotations

import os
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np

import nearrigid

from ..animation import Animation
from ..errors import InputError
from .mesh_formats import _read_mesh_file
from .text_scan import _read_bytes


_ZIP_LOCAL_HEADER = struct.Struct("<4s5H3L2H")
_NPY_HEADERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
#: Deflate's largest expansion (about 1032:1) with room: a member claiming more is damaged.
_MAX_DEFLATE_RATIO = 1100
_ZIP_ERRORS = (OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error, NotImplementedError, RuntimeError,
               struct.error, OverflowError)


def _npy_header(path: Path, f, name: str):
    """``shape, fortran_order, dtype`` of the ``.npy`` member open in ``f`` (left at its data)."""
    try:
        version = np.lib.format.read_magic(f)
        read = _NPY_HEADERS.get(version) or (lambda fp: np.lib.format._read_array_header(fp, version))
        shape, fortran, dtype = read(f)
    except _ZIP_ERRORS as exc:
        raise InputError(path, f"member {name}.npy is not a readable .npy array ({exc})") from None
    if dtype.hasobject:
        raise InputError(path, f"'{name}' holds Python objects (a pickled object array), which is never loaded; "
                               f"store numbers, and names as a fixed-width string array")
    return shape, fortran, dtype


def _member_start(path: Path, f, info: zipfile.ZipInfo) -> int:
    """File offset of a member's bytes, from its local header."""
    f.seek(info.header_offset)
    fields = _ZIP_LOCAL_HEADER.unpack(f.read(_ZIP_LOCAL_HEADER.size).ljust(_ZIP_LOCAL_HEADER.size, b"\0"))
    if fields[0] != b"PK\x03\x04":
        raise InputError(path, f"member {info.filename} has no local header where the zip directory says (damaged?)")
    return info.header_offset + _ZIP_LOCAL_HEADER.size + fields[-2] + fields[-1]


def _npz_member(path: Path, zf: zipfile.ZipFile, name: str) -> np.ndarray:
    """One ``.npy`` member, its header checked against the bytes it has before anything is allocated.

    A header claiming more (or fewer) bytes than the member holds is refused in one line, so a
    damaged or truncated file never asks for a huge array, and object arrays are never unpickled.
    An uncompressed member is read straight from the file (``np.fromfile`` at its offset: no copy
    through the zip reader, about 3x faster than ``np.load`` for 634 MB).
    """
    info = zf.getinfo(name + ".npy")
    stored = info.compress_type == zipfile.ZIP_STORED
    if not stored and info.file_size > _MAX_DEFLATE_RATIO * max(info.compress_size, 1):
        raise InputError(path, f"member {name}.npy claims {info.file_size} bytes from {info.compress_size} "
                               f"compressed ones (damaged?)")
    try:
        with zf.open(info) as member:
            shape, fortran, dtype = _npy_header(path, member, name)
            header = member.tell()
            nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
            if nbytes != info.file_size - header:
                raise InputError(path, f"'{name}': its header says shape {shape} of {dtype} = {nbytes} bytes, the "
                                       f"member holds {info.file_size - header} (cut off or damaged?)")
            arr = np.empty(nbytes // max(dtype.itemsize, 1), dtype=dtype)
            if stored and not info.flag_bits & 0x1:
                _read_stored(path, info, header, memoryview(arr).cast("B"))
            elif nbytes and member.readinto(memoryview(arr).cast("B")) != nbytes:
                raise EOFError("fewer bytes than its header says")
            elif not nbytes:
                member.read()  # the zip reader checks the CRC at the member's end
    except InputError:
        raise
    except _ZIP_ERRORS as exc:
        raise InputError(path, f"member {name}.npy cannot be read ({exc}; cut off or damaged?)") from None
    return arr.reshape(shape[::-1]).T if fortran else arr.reshape(shape)


_CHUNK = 64 << 20


def _read_stored(path: Path, info: zipfile.ZipInfo, header: int, out: memoryview) -> None:
    """An uncompressed member's data read into ``out`` straight from the file, its CRC-32 checked.

    In chunks while they are in cache (the CRC costs about 0.4 s per GB of CPU); ``np.load``
    copies a member through the zip reader instead (twice the memory, about 3x slower).
    """
    with open(path, "rb", buffering=0) as f:
        start = _member_start(path, f, info)
        if start + header + len(out) > os.fstat(f.fileno()).st_size:
            raise InputError(path, f"member {info.filename} ends beyond the end of the file (cut off?)")
        f.seek(start)
        crc = zlib.crc32(f.read(header))
        done = 0
        while done < len(out):
            got = f.readinto(out[done:done + _CHUNK])
            if not got:
                raise InputError(path, f"member {info.filename} ends beyond the end of the file (cut off?)")
            crc = zlib.crc32(out[done:done + got], crc)
            done += got
    if crc != info.CRC:
        raise InputError(path, f"member {info.filename} fails its CRC-32 check (damaged bytes?)")


def _open_npz(path: Path) -> zipfile.ZipFile:
    """The zip archive of an ``.npz``, or one line saying what the file is instead."""
    try:
        return zipfile.ZipFile(path)
    except _ZIP_ERRORS as exc:
        reason = str(exc)
    head = _read_bytes(path)[:8]
    if head.startswith(b"\x93NUMPY"):
        problem = "a single .npy array, not an .npz archive; save frames and faces with np.savez"
    elif head.startswith(b"PK"):
        problem = f"a damaged or cut-off zip archive ({reason})"
    else:
        problem = f"not an .npz archive (a zip of .npy arrays); it starts with the bytes {head!r}"
    raise InputError(path, problem)


def _read_npz(path: Path) -> Animation:
    with _open_npz(path) as zf:
        keys = {n.removesuffix(".npy") for n in zf.namelist() if n.endswith(".npy")}
        missing = {"frames", "faces"} - keys
        if missing:
            raise InputError(path, f"npz needs arrays 'frames' (T, V, 3) and 'faces' (F, 3); missing "
                                   f"{', '.join(sorted(missing))} (has: {', '.join(sorted(keys)) or 'none'})")
        frames, faces = _npz_member(path, zf, "frames"), _npz_member(path, zf, "faces")
        names = _npz_member(path, zf, "frame_names") if "frame_names" in keys else None
    try:
        X = nearrigid.validate.as_frames(frames, name="'frames'", min_frames=1)
        F = nearrigid.validate.as_faces(faces, X.shape[1], name="'faces'")
    except nearrigid.InputError as exc:
        raise InputError(path, str(exc)) from None
    if names is not None:
        names = [str(s) for s in np.asarray(names).reshape(-1)]
        if len(names) != X.shape[0]:
            raise InputError(path, f"'frame_names' has {len(names)} entries, expected {X.shape[0]} (one per frame)")
    else:
        names = [f"{path.stem}_{t:04d}" for t in range(X.shape[0])]
    return Animation(X, F, names, str(path))


_PC2_HEADER = struct.Struct("<12siiffi")


def read_pc2(path) -> np.ndarray:
    """Read a ``POINTCACHE2`` point cache.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    samples : (S, P, 3) float64
        The cached positions, sample by sample.

    Notes
    -----
    Layout (little-endian): ``b'POINTCACHE2\\0'``, int32 version (1), int32 numPoints, float32
    startFrame, float32 sampleRate, int32 numSamples, then float32 ``xyz`` per point per sample.
    The file size must match the header exactly.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file")
    data = _read_bytes(path)
    if len(data) < _PC2_HEADER.size:
        raise InputError(path, f"{len(data)} bytes, shorter than the {_PC2_HEADER.size}-byte POINTCACHE2 header")
    magic, version, points, _start, _rate, samples = _PC2_HEADER.unpack_from(data)
    if magic != b"POINTCACHE2\0":
        raise InputError(path, f"expected the signature b'POINTCACHE2\\0', got {magic!r}")
    if version != 1:
        raise InputError(path, f"POINTCACHE2 version {version}; only version 1 is supported")
    if points <= 0 or samples < 0:
        raise InputError(path, f"header says {points} points and {samples} samples; expected positive counts")
    expect = _PC2_HEADER.size + 12 * points * samples
    if len(data) != expect:
        raise InputError(path, f"header says {samples} samples x {points} points = {expect} bytes, the file has "
                               f"{len(data)} (cut off or wrong header?)")
    X = np.frombuffer(data, dtype="<f4", offset=_PC2_HEADER.size).reshape(samples, points, 3).astype(np.float64)
    bad = ~np.isfinite(X).all(axis=2)
    if bad.any():
        s, p = (int(i) for i in np.argwhere(bad)[0])
        raise InputError(path, f"sample {s}, point {p} has a NaN or infinite coordinate; expected finite numbers")
    return X


def _read_pc2_animation(pc2: Path, mesh: Path, progress) -> Animation:
    ref = _read_mesh_file(mesh)
    X = read_pc2(pc2)
    if X.shape[1] != ref.V.shape[0]:
        raise InputError(pc2, f"{X.shape[1]} points per sample, but the mesh {mesh.name} has {ref.V.shape[0]} vertices")
    frames = np.empty((X.shape[0] + 1,) + ref.V.shape)
    frames[0] = ref.V
    frames[1:] = X
    if progress is not None:
        progress(frames.shape[0], frames.shape[0])
    names = [mesh.stem] + [f"{pc2.stem}_{s:04d}" for s in range(X.shape[0])]
    return Animation(frames, ref.F, names, f"{pc2} + {mesh}")
