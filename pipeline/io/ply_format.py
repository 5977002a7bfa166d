"""PLY (ASCII and binary, little and big endian) as a per-frame mesh format: :func:`_parse_ply`.

Read through :mod:`pipeline.io.mesh_formats` (which dispatches on the extension) and
:mod:`pipeline.io.readers`; the shared scanning and checks are :mod:`pipeline.io.text_scan`'s.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import InputError
from .text_scan import (
    _BOM,
    _as_buffer,
    _bad_number_error,
    _BadNumbers,
    _check_face_range,
    _check_finite,
    _clean_text,
    _columns,
    _lines_numbers,
    _nonblank_lines,
)


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


_MAGIC = re.compile(rb"ply[ \t]*(\r\n|\r|\n)")


def _header_end(path: Path, data: bytes) -> int:
    """Where the body starts: after the ``end_header`` line, ended as the ``ply`` line is.

    The first line's end (``\\n``, ``\\r\\n`` or a lone ``\\r``) is the header's, so a binary
    body that starts with a ``\\n`` byte after a ``\\r`` header is not cut one byte late.
    """
    magic = _MAGIC.match(data)
    if magic is None:
        raise InputError(path, "expected a PLY file starting with a 'ply' line")
    eol = magic.group(1)
    end = data.find(eol + b"end_header")
    if end < 0:
        raise InputError(path, "PLY header has no 'end_header' line (file cut off?)")
    rest = re.compile(rb"[ \t]*" + re.escape(eol)).match(data, end + len(eol) + 10)
    if rest is None:
        raise InputError(path, "PLY 'end_header' line does not end as the 'ply' line does (file cut off or corrupted?)")
    return rest.end()


def _ply_header(path: Path, data: bytes):
    body_start = _header_end(path, data)
    header = _clean_text(path, data[:body_start])  # NUL and other control bytes refused with their line
    fmt = None
    elements = []  # [name, count, [(name, type) | (name, "list", count_type, item_type)]]
    for raw in header.decode("ascii", "replace").splitlines()[1:-1]:
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append([words[1], int(words[2]), []])
                if elements[-1][1] < 0 or len(words) != 3:
                    raise ValueError
            elif words[0] == "property":
                if not elements:
                    raise ValueError
                if words[1] == "list":
                    elements[-1][2].append((words[4], "list", _PLY_TYPES[words[2]], _PLY_TYPES[words[3]]))
                else:
                    elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise ValueError
        except (ValueError, IndexError, KeyError):
            raise InputError(path, f"bad PLY header line {raw.strip()[:60]!r}") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(path, f"unknown PLY format {fmt!r}; expected ascii or binary_little/big_endian")
    names = [e[0] for e in elements]
    for need in ("vertex", "face"):
        if need not in names:
            raise InputError(path, f"PLY file has no '{need}' element (elements: {', '.join(names) or 'none'})")
    vprops = [p[0] for p in elements[names.index("vertex")][2]]
    for axis in "xyz":
        if axis not in vprops:
            raise InputError(path, f"PLY vertex element has no '{axis}' property (properties: {', '.join(vprops)})")
    return fmt, elements, body_start


def _face_list_position(path, props):
    lists = [i for i, p in enumerate(props) if len(p) == 4]
    if len(lists) != 1:
        raise InputError(path, f"PLY face element must have exactly one list property (vertex_indices), got {len(lists)}")
    return lists[0]


def _parse_ply(path: Path, data: bytes) -> tuple[np.ndarray, np.ndarray]:
    data = data.removeprefix(_BOM)  # a UTF-8 byte-order mark before 'ply': offsets count from after it
    fmt, elements, body = _ply_header(path, data)
    if fmt == "ascii":
        return _parse_ply_ascii(path, _clean_text(path, data), elements, body)
    endian = "<" if fmt == "binary_little_endian" else ">"
    offset = body
    V = F = None
    for name, count, props in elements:
        if name == "face":
            pos = _face_list_position(path, props)
            fields = []
            for i, p in enumerate(props):
                if i == pos:
                    fields += [("__n", endian + p[2]), ("__idx", endian + p[3], (3,))]
                else:
                    fields.append((f"__{i}", endian + p[1]))
        else:
            if any(len(p) == 4 for p in props):
                if V is not None and F is not None:
                    break
                raise InputError(path, f"PLY element '{name}' with list properties before the mesh is not supported")
            fields = [(f"__{i}", endian + p[1]) for i, p in enumerate(props)]
        dt = np.dtype(fields)
        avail = (len(data) - offset) // dt.itemsize if dt.itemsize else 0
        got = min(count, max(avail, 0))
        rec = np.frombuffer(data, dtype=dt, count=got, offset=offset) if got else np.zeros(0, dt)
        if name == "face":
            # Records are fixed-size only while faces are triangles, so the first record whose
            # count is not 3 is exactly the first non-triangle face.
            wrong = np.flatnonzero(rec["__n"] != 3)
            if wrong.size:
                k = int(wrong[0])
                c = int(rec["__n"][k])
                raise InputError(path, f"face {k} has {c} vertices; only triangles are supported"
                                       + (" (triangulate the mesh first)" if c > 3 else ""))
        if got < count:
            raise InputError(path, f"PLY element '{name}' declares {count} records but the file holds only "
                                   f"{got} (file cut off?)")
        if name == "vertex":
            names = [p[0] for p in props]
            V = np.stack([rec[f"__{names.index(a)}"].astype(np.float64) for a in "xyz"], axis=1)
        elif name == "face":
            F = rec["__idx"].astype(np.int64)
        offset += count * dt.itemsize
        if V is not None and F is not None:
            break
    return _finish_ply(path, V, F)


def _parse_ply_ascii(path, data, elements, body):
    buf = _as_buffer(data[body:])
    starts, ends, lines = _nonblank_lines(buf)
    header_lines = data[:body].count(b"\n")
    line = 0
    V = F = None
    for name, count, props in elements:
        if line + count > lines.size:
            raise InputError(path, f"PLY element '{name}' declares {count} lines but only {lines.size - line} "
                                   f"remain (file cut off?)")
        sel = lines[line:line + count]
        if name in ("vertex", "face"):
            try:
                vals, counts = _lines_numbers(buf, starts, ends, sel)
            except _BadNumbers:
                raise _bad_number_error(path, data, sel + header_lines, False, name) from None
            if name == "vertex":
                names = [p[0] for p in props]
                if any(len(p) == 4 for p in props):
                    raise InputError(path, "PLY vertex element with list properties is not supported")
                wrong = counts != len(props)
                if wrong.any():
                    k = int(np.argmax(wrong))
                    raise InputError(path, f"line {int(sel[k]) + header_lines + 1}: vertex {k} has "
                                           f"{int(counts[k])} values, expected {len(props)}")
                V = _columns(vals, counts, [names.index(a) for a in "xyz"])
                _check_finite(path, V, sel + header_lines)
            else:
                pos = _face_list_position(path, props)
                offsets = np.cumsum(counts) - counts
                sizes = vals[np.minimum(offsets + pos, vals.size - 1)]
                wrong = (sizes != 3) | (counts != len(props) + 3)
                if wrong.any():
                    k = int(np.argmax(wrong))
                    c = int(sizes[k]) if np.isfinite(sizes[k]) else -1
                    where = f"line {int(sel[k]) + header_lines + 1}: face {k}"
                    if c > 3:
                        raise InputError(path, f"{where} has {c} vertices; only triangles are supported "
                                               f"(triangulate the mesh first)")
                    raise InputError(path, f"{where} has {int(counts[k])} values, expected {len(props) + 3} "
                                           f"(3 vertex indices; file cut off or corrupted?)")
                Ff = _columns(vals, counts, (pos + 1, pos + 2, pos + 3))
                if not np.all(Ff == np.round(Ff)):
                    raise InputError(path, "PLY face element has non-integer vertex indices")
                F = Ff.astype(np.int64)
        line += count
        if V is not None and F is not None:
            break
    return _finish_ply(path, V, F)


def _finish_ply(path, V, F):
    if V is None or F is None:
        raise InputError(path, "PLY file holds no vertex or face data")
    if V.shape[0] == 0 or F.shape[0] == 0:
        raise InputError(path, f"PLY file has {V.shape[0]} vertices and {F.shape[0]} faces; expected a non-empty triangle mesh")
    _check_finite(path, V)
    _check_face_range(path, F, V.shape[0])
    return np.ascontiguousarray(V), np.ascontiguousarray(F)
