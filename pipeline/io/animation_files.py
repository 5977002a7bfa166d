"""Whole-animation files: ``.npz`` archives and ``.pc2`` point caches.

Apart from :mod:`pipeline.io.mesh_formats` because each holds every frame in one binary file (no
text to scan, no frame files to match up); a ``.pc2`` takes its connectivity and reference pose
from one mesh file read there.
"""

from __future__ import annotations

import struct
import zipfile
from pathlib import Path

import numpy as np

import nearrigid

from ..animation import Animation
from ..errors import InputError
from .mesh_formats import _read_mesh_file
from .text_scan import _read_bytes


_ZIP_LOCAL_HEADER = struct.Struct("<4s5H3L2H")


def _stored_npy(path: Path, zf: zipfile.ZipFile, name: str):
    """Fast path: an uncompressed ``.npz`` member read straight from the file, else None.

    ``np.load`` copies a member through the zip reader (a bytes object, then the array: twice
    the memory, 1.6-2.0 s for 634 MB); ``np.lib.format.read_array`` on the file itself, seeked
    to the member's data, reads it once with ``np.fromfile`` (about 3x faster).
    """
    try:
        info = zf.getinfo(name + ".npy")
    except KeyError:
        return None
    if info.compress_type != zipfile.ZIP_STORED or info.flag_bits & 0x1:  # compressed or encrypted
        return None
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        head = f.read(_ZIP_LOCAL_HEADER.size)
        if len(head) != _ZIP_LOCAL_HEADER.size:
            return None
        fields = _ZIP_LOCAL_HEADER.unpack(head)
        if fields[0] != b"PK\x03\x04":
            return None
        start = info.header_offset + _ZIP_LOCAL_HEADER.size + fields[-2] + fields[-1]
        f.seek(start)
        try:
            arr = np.lib.format.read_array(f, allow_pickle=False)
        except (ValueError, OSError, EOFError):
            return None
        if f.tell() - start != info.file_size:  # header and member size disagree: let np.load judge
            return None
    return arr


def _read_npz(path: Path) -> Animation:
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = set(z.files)
            missing = {"frames", "faces"} - keys
            if missing:
                raise InputError(path, f"npz needs arrays 'frames' (T, V, 3) and 'faces' (F, 3); missing "
                                       f"{', '.join(sorted(missing))} (has: {', '.join(sorted(keys)) or 'none'})")
            frames = _stored_npy(path, z.zip, "frames")
            if frames is None:
                frames = z["frames"]
            faces = z["faces"]
            names = z["frame_names"] if "frame_names" in keys else None
    except InputError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise InputError(path, f"not a readable .npz archive ({exc})") from None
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
