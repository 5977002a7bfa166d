"""Read meshes and animations from disk, keeping the files' vertex and face order exactly.

Formats
-------
``.obj``
    Own vectorised parser (Open3D's renumbers vertices). ``v x y z [w | r g b [a]]`` lines give
    the vertices (extra columns ignored), ``f`` lines the triangles in any of the ``a``, ``a/b``,
    ``a/b/c`` and ``a//c`` forms with 1-based or negative (relative) indices; ``#`` comments,
    ``\\r\\n`` line ends, leading blanks and every other statement (``vt``, ``vn``, ``o``, ``g``,
    ``usemtl`` ...) are allowed and ignored. Line continuations (``\\``) are not supported.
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
    ``frames[0]`` is the reference pose (what :func:`pipeline.writers.write_animation` writes).
    Uncompressed members are read straight from the file (no copy through the zip reader).
``.pc2``
    A point cache (``POINTCACHE2``) plus one mesh giving the connectivity, passed together as
    ``read_animation(["anim.pc2", "mesh.obj"])`` (or ``read_animation("anim.pc2",
    reference="mesh.obj")``). The mesh's own positions are frame 0, the reference pose; the
    cache's samples follow as frames 1..S.

Every problem with a file raises :class:`pipeline.errors.InputError` naming the file (and the
line for text formats) and saying what was expected and what was found.
"""

from __future__ import annotations

import glob
import logging
import os
import re
import signal
import struct
import sys
import time
import zipfile
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

import nearrigid

from .animation import Animation
from .errors import InputError

log = logging.getLogger(__name__)

#: Per-frame mesh formats read from folders, globs and lists.
MESH_EXTENSIONS = (".obj", ".ply", ".off", ".stl")
#: Whole-animation formats.
ANIMATION_EXTENSIONS = (".npz", ".pc2")

Progress = Callable[[int, int], None]

_NL = 10
_HASH = 35
_SLASH = 47
_GLOB_CHARS = re.compile(r"[*?\[]")


# ----------------------------------------------------------------------------------------------
# Vectorised text scanning shared by the OBJ, OFF, PLY and STL readers.
# Bytes <= 0x20 (space, tab, \r, \n, ...) are whitespace; every block ends with b"\n".
# ----------------------------------------------------------------------------------------------

class _BadNumbers(Exception):
    """A block of text did not parse as numbers; the caller finds the line and says so."""


def _read_bytes(path: Path) -> bytes:
    try:
        data = path.read_bytes()
    except IsADirectoryError:
        raise InputError(path, "is a folder, expected a file") from None
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror or exc})") from None
    if not data.strip():
        raise InputError(path, "empty file")
    return data


def _as_buffer(data: bytes) -> np.ndarray:
    if not data.endswith(b"\n"):
        data = data + b"\n"
    return np.frombuffer(data, dtype=np.uint8)


def _line_table(buf: np.ndarray):
    """``(starts, ends)`` of every line; ``ends`` points at the line's ``\\n``."""
    ends = np.flatnonzero(buf == _NL)
    starts = np.empty_like(ends)
    starts[0] = 0
    starts[1:] = ends[:-1] + 1
    return starts, ends


def _first_nonblank(buf: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Index of each line's first non-blank byte (its ``\\n`` for a blank line)."""
    c = buf[starts]
    lead = (c <= 32) & (c != _NL)
    if not lead.any():
        return starts
    # Rare (indented files): one reversed running minimum gives "next non-blank at or after i".
    pos = np.arange(buf.size, dtype=np.int64)
    nonblank = (buf > 32) | (buf == _NL)
    nxt = np.minimum.accumulate(np.where(nonblank, pos, buf.size - 1)[::-1])[::-1]
    return nxt[starts]


def _gather(buf: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Concatenate ``buf[lo[i]:hi[i]]`` (sorted, non-overlapping ranges) into a new array."""
    if lo.size == 0:
        return np.zeros(0, dtype=np.uint8)
    if lo.size <= 256:  # the usual case: a few runs of consecutive lines
        return np.concatenate([buf[a:b] for a, b in zip(lo.tolist(), hi.tolist())])
    marks = np.zeros(buf.size + 1, dtype=np.int8)
    marks[lo] = 1
    marks[hi] -= 1
    keep = np.cumsum(marks[:-1], dtype=np.int8).view(bool)
    return buf[keep]


def _select_lines(buf, starts, ends, lines, blank_at=None):
    """The given lines (sorted indices into ``starts``/``ends``) glued into a new block.

    Each line keeps its ``\\n``; runs of consecutive lines are copied in one piece. ``blank_at``
    (file positions, ``(len(lines),)`` or ``(len(lines), k)``, e.g. a keyword) are overwritten
    with spaces. Returns the block and each line's start in it.
    """
    if lines.size == 0:
        return np.zeros(0, dtype=np.uint8), lines
    brk = np.flatnonzero(np.diff(lines) != 1)
    run_first = np.concatenate(([0], brk + 1))
    run_last = np.concatenate((brk, [lines.size - 1]))
    lo = starts[lines[run_first]]
    hi = ends[lines[run_last]] + 1
    block = _gather(buf, lo, hi)
    length = hi - lo
    shift = np.repeat(np.cumsum(length) - length - lo, run_last - run_first + 1)
    if blank_at is not None:
        block[blank_at + (shift[:, None] if blank_at.ndim == 2 else shift)] = 32
    return block, starts[lines] + shift


def _blank_comments(block: np.ndarray) -> np.ndarray:
    """Copy of ``block`` with every ``#`` and the rest of its line blanked."""
    pos = np.arange(block.size, dtype=np.int64)
    # The latest '#' or newline at or before i, tagged in the low bit: a running maximum says
    # whether i lies after a '#' that no newline has ended yet.
    tag = np.where(block == _HASH, 2 * pos + 1, np.where(block == _NL, 2 * pos, -1))
    latest = np.maximum.accumulate(tag)
    inside = (latest & 1).astype(bool) & (latest >= 0)
    out = block.copy()
    out[inside] = 32
    return out


def _token_starts(block: np.ndarray) -> np.ndarray:
    """Mask of the first byte of every whitespace-separated token."""
    blank = block <= 32
    start = np.empty(block.size, dtype=bool)
    start[:1] = ~blank[:1]
    np.less(blank[1:], blank[:-1], out=start[1:])  # blank before, non-blank here
    return start


def _count_per_line(token_pos: np.ndarray, line_starts: np.ndarray) -> np.ndarray:
    """Tokens on each line, from sorted token positions and line starts."""
    if line_starts.size == 0:
        return np.zeros(0, dtype=np.int64)
    return np.diff(np.searchsorted(token_pos, line_starts), append=token_pos.size).astype(np.int64)


def _line_starts_of(block: np.ndarray) -> np.ndarray:
    nl = np.flatnonzero(block == _NL)
    return np.concatenate(([0], nl[:-1] + 1)) if nl.size else nl


def _parse(block: np.ndarray, dtype, total: int) -> np.ndarray:
    if total == 0:  # np.fromstring reads a blank string as [-1.]
        return np.zeros(0, dtype=dtype)
    try:
        values = np.fromstring(block.tobytes(), dtype=dtype, sep=" ")
    except ValueError:
        raise _BadNumbers from None
    if values.size != total:  # e.g. a NUL byte ends the C string early
        raise _BadNumbers
    return values


def _numbers(block: np.ndarray, dtype, line_starts=None) -> tuple[np.ndarray, np.ndarray]:
    """Parse whitespace-separated numbers in ``block`` (lines ending in ``\\n``).

    Returns the flat values and the count of numbers on each line; raises ``_BadNumbers`` if a
    token is not a number of ``dtype``.
    """
    if line_starts is None:
        line_starts = _line_starts_of(block)
    tokens = np.flatnonzero(_token_starts(block))
    return _parse(block, dtype, tokens.size), _count_per_line(tokens, line_starts)


def _lines_numbers(buf, starts, ends, lines) -> tuple[np.ndarray, np.ndarray]:
    """Floats on the given lines and their count per line."""
    block, line_starts = _select_lines(buf, starts, ends, lines)
    return _numbers(block, np.float64, line_starts)


def _obj_corner_indices(block: np.ndarray, line_starts: np.ndarray):
    """Vertex index of every corner of the ``f`` lines in ``block``, and the corners per line.

    Corners may be ``v``, ``v/vt``, ``v/vt/vn`` or ``v//vn``: slashes become blanks, all the
    numbers are parsed, and the first number of each corner is kept.
    """
    if not (block == _SLASH).any():
        return _numbers(block, np.int64, line_starts)
    corner = _token_starts(block)
    spaced = block.copy()
    spaced[spaced == _SLASH] = 32
    number_pos = np.flatnonzero(_token_starts(spaced))
    values = _parse(spaced, np.int64, number_pos.size)
    # A corner starting with "/" has no vertex index and is simply not counted (a short face).
    keep = np.flatnonzero(corner[number_pos])
    return values[keep], _count_per_line(number_pos[keep], line_starts)


def _columns(values: np.ndarray, counts: np.ndarray, cols: Sequence[int]) -> np.ndarray:
    """``(lines, len(cols))`` table of the given columns of each line's numbers."""
    cols = np.asarray(cols, dtype=np.int64)
    if counts.size and np.all(counts == counts[0]):
        return values.reshape(counts.size, int(counts[0]))[:, cols]
    offsets = np.cumsum(counts) - counts
    return values[offsets[:, None] + cols[None, :]]


_FLOAT_RE = re.compile(rb"[+-]?((\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|inf(inity)?|nan)", re.IGNORECASE)
_INT_RE = re.compile(rb"[+-]?\d+")


def _locate_bad_token(data: bytes, line_numbers: Iterable[int], integer: bool, keyword: bool, obj_face: bool):
    """Error path only: the first ``(line number, token)`` that is not a number."""
    lines = data.split(b"\n")
    pattern = _INT_RE if integer else _FLOAT_RE
    for ln in line_numbers:
        text = lines[ln].split(b"#", 1)[0].replace(b"\x00", b" \\0 ")
        tokens = text.split()[1 if keyword else 0:]
        if obj_face:
            tokens = [part for t in tokens for part in t.split(b"/") if part]
        for tok in tokens:
            if not pattern.fullmatch(tok):
                return ln + 1, tok.decode("utf-8", "replace")[:40]
    return None, None


def _bad_number_error(path, data, line_numbers, integer, what, keyword=False, obj_face=False) -> InputError:
    ln, tok = _locate_bad_token(data, line_numbers, integer, keyword, obj_face)
    kind = "an integer" if integer else "a number"
    if ln is None:
        return InputError(path, f"cannot parse the {what} as numbers (binary or corrupted text?)")
    return InputError(path, f"line {ln}: expected {kind} in a {what} line, got {tok!r} (file cut off or corrupted?)")


def _check_finite(path, V: np.ndarray, line_numbers=None):
    bad = ~np.isfinite(V).all(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        where = f"line {int(line_numbers[k]) + 1}: " if line_numbers is not None else ""
        raise InputError(path, f"{where}vertex {k} has a NaN or infinite coordinate "
                               f"({int(bad.sum())} such vertices); expected finite numbers")


def _check_face_range(path, F: np.ndarray, n: int, line_numbers=None, base: int = 0):
    bad = (F < 0) | (F >= n)
    if bad.any():
        k = int(np.argmax(bad.any(axis=1)))
        j = int(F[k][bad[k]][0]) + base
        where = f"line {int(line_numbers[k]) + 1}: a face" if line_numbers is not None else f"face {k}"
        raise InputError(path, f"{where} references vertex {j} but the file has {n} vertices "
                               f"(valid {base}..{n - 1 + base}); file cut off or corrupted?")


# ----------------------------------------------------------------------------------------------
# OBJ
# ----------------------------------------------------------------------------------------------

def _obj_lines(buf: np.ndarray):
    """Line table of an OBJ buffer and the indices of its ``v`` and ``f`` lines."""
    starts, ends = _line_table(buf)
    first = _first_nonblank(buf, starts)
    c0 = buf[first]
    c1 = buf[np.minimum(first + 1, buf.size - 1)]
    one_letter = c1 <= 32  # "v " / "f " but not "vt", "vn", "fo"
    vlines = np.flatnonzero((c0 == ord("v")) & one_letter)
    flines = np.flatnonzero((c0 == ord("f")) & one_letter)
    return starts, ends, first, vlines, flines


def _obj_vertices(path: Path, data: bytes, buf, starts, ends, first, vlines) -> np.ndarray:
    """``(n, 3)`` positions of the ``v`` lines (the keyword blanked, comments ignored)."""
    vblock, vstarts = _select_lines(buf, starts, ends, vlines, blank_at=first[vlines])
    if (vblock == _HASH).any():
        vblock = _blank_comments(vblock)
    try:
        values, counts = _numbers(vblock, np.float64, vstarts)
    except _BadNumbers:
        raise _bad_number_error(path, data, vlines, False, "vertex", keyword=True) from None
    short = counts < 3
    if short.any():
        k = int(np.argmax(short))
        raise InputError(path, f"line {int(vlines[k]) + 1}: vertex with {int(counts[k])} coordinates, "
                               f"expected 3 (file cut off or corrupted?)")
    V = _columns(values, counts, (0, 1, 2))
    _check_finite(path, V, vlines)
    return V


def _parse_obj(path: Path, data: bytes) -> tuple[np.ndarray, np.ndarray]:
    V, F, _ = _parse_obj_with_tail(path, data)
    return V, F


def _parse_obj_with_tail(path: Path, data: bytes):
    """``V, F`` and where the face tail starts: the first ``f`` line, if no ``v`` line follows it.

    Two files with the same tail and no face line before it have the same faces (relative
    indices included, once their vertex counts agree): :func:`_obj_frame_vertices` then parses
    only the vertices of a frame.
    """
    buf = _as_buffer(data)
    starts, ends, first, vlines, flines = _obj_lines(buf)
    if vlines.size == 0:
        raise InputError(path, "no vertices ('v x y z' lines); is this an OBJ file?")
    if flines.size == 0:
        raise InputError(path, "no faces ('f a b c' lines); expected a triangle mesh")

    # Vertices: the "v" lines glued together with the keyword blanked.
    V = _obj_vertices(path, data, buf, starts, ends, first, vlines)
    n = V.shape[0]

    fblock, fstarts = _select_lines(buf, starts, ends, flines, blank_at=first[flines])
    if (fblock == _HASH).any():
        fblock = _blank_comments(fblock)
    try:
        idx, counts = _obj_corner_indices(fblock, fstarts)
    except _BadNumbers:
        raise _bad_number_error(path, data, flines, True, "face", keyword=True, obj_face=True) from None
    wrong = counts != 3
    if wrong.any():
        k = int(np.argmax(wrong))
        c = int(counts[k])
        if c > 3:
            problem = f"face with {c} vertices; only triangles are supported (triangulate the mesh first)"
        else:
            problem = f"face with {c} vertices, expected 3 (file cut off or corrupted?)"
        raise InputError(path, f"line {int(flines[k]) + 1}: {problem}")
    F = idx.reshape(-1, 3)
    if (F == 0).any():
        k = int(np.argmax((F == 0).any(axis=1)))
        raise InputError(path, f"line {int(flines[k]) + 1}: vertex index 0; OBJ indices start at 1 "
                               f"(or count back from -1)")
    neg = F < 0
    if neg.any():
        # -1 is the latest vertex defined above the face's line.
        before = np.searchsorted(vlines, flines)
        F = np.where(neg, before[:, None] + F, F - 1)
    else:
        F = F - 1
    _check_face_range(path, F, n, flines, base=1)
    tail_start = int(starts[flines[0]]) if vlines[-1] < flines[0] else None
    return V, np.ascontiguousarray(F), tail_start


def _line_end_variants(tail: bytes) -> tuple:
    """``tail`` as it is, with ``\\r\\n`` line ends and with ``\\n`` ones (blanks to the parser)."""
    lf = tail.replace(b"\r\n", b"\n")
    return tuple(dict.fromkeys((tail, lf, lf.replace(b"\n", b"\r\n"))))


def _obj_frame_vertices(path: Path, data: bytes, tails: tuple):
    """Vertices of an OBJ frame that ends with one of the reference's face ``tails``, else None.

    Only the part before the tail is parsed; it must hold no face line. Errors in it are
    reported with the same line numbers as a full parse (it is a prefix of the file).
    """
    for tail in tails:
        cut = len(data) - len(tail)
        if cut > 0 and data[cut - 1] == _NL and data.endswith(tail):
            break
    else:
        return None
    head = data[:cut]
    buf = np.frombuffer(head, dtype=np.uint8)
    starts, ends, first, vlines, flines = _obj_lines(buf)
    if flines.size or vlines.size == 0:
        return None
    return _obj_vertices(path, data, buf, starts, ends, first, vlines)


# ----------------------------------------------------------------------------------------------
# OFF
# ----------------------------------------------------------------------------------------------

def _nonblank_lines(buf: np.ndarray):
    """``starts, ends`` of every line and the indices of the lines holding any token."""
    starts, ends = _line_table(buf)
    counts = _count_per_line(np.flatnonzero(_token_starts(buf)), starts)
    return starts, ends, np.flatnonzero(counts > 0)


def _parse_off(path: Path, data: bytes) -> tuple[np.ndarray, np.ndarray]:
    buf = _as_buffer(data)
    if (buf == _HASH).any():
        buf = _blank_comments(buf)
    starts, ends, lines = _nonblank_lines(buf)
    text = lambda i: buf[starts[lines[i]]:ends[lines[i]]].tobytes().split()  # noqa: E731 - header only
    head = text(0)
    keyword = head[0].upper()
    if not keyword.endswith(b"OFF") or keyword.startswith(b"4") or keyword.startswith(b"N4"):
        raise InputError(path, f"expected an 'OFF' header on the first line, got {head[0][:20].decode('ascii', 'replace')!r}")
    if b"BINARY" in (t.upper() for t in head[1:]):
        raise InputError(path, "binary OFF is not supported; save it as ASCII OFF, OBJ or PLY")
    counts_tokens, body = head[1:], 1
    if not counts_tokens:
        if lines.size < 2:
            raise InputError(path, "missing the 'vertices faces edges' counts line after the header")
        counts_tokens, body = text(1), 2
    try:
        nv, nf = int(counts_tokens[0]), int(counts_tokens[1])
    except (ValueError, IndexError):
        raise InputError(path, f"expected 'vertices faces edges' counts, got {b' '.join(counts_tokens)[:60].decode('ascii', 'replace')!r}") from None
    if nv <= 0 or nf <= 0:
        raise InputError(path, f"header declares {nv} vertices and {nf} faces; expected a non-empty triangle mesh")
    have = lines.size - body
    if have < nv + nf:
        raise InputError(path, f"header declares {nv} vertices and {nf} faces but only {have} data lines follow "
                               f"(file cut off?)")
    vsel = lines[body:body + nv]
    fsel = lines[body + nv:body + nv + nf]
    try:
        vvals, vcounts = _lines_numbers(buf, starts, ends, vsel)
    except _BadNumbers:
        raise _bad_number_error(path, data, vsel, False, "vertex") from None
    if (vcounts < 3).any():
        k = int(np.argmax(vcounts < 3))
        raise InputError(path, f"line {int(vsel[k]) + 1}: vertex with {int(vcounts[k])} coordinates, expected 3")
    V = _columns(vvals, vcounts, (0, 1, 2))
    _check_finite(path, V, vsel)
    try:
        fvals, fcounts = _lines_numbers(buf, starts, ends, fsel)
    except _BadNumbers:
        raise _bad_number_error(path, data, fsel, False, "face") from None
    offsets = np.cumsum(fcounts) - fcounts
    sizes = fvals[offsets]
    wrong = (sizes != 3) | (fcounts < 4)
    if wrong.any():
        k = int(np.argmax(wrong))
        c = int(sizes[k]) if sizes[k] == sizes[k] else -1
        if c > 3:
            problem = f"face {k} has {c} vertices; only triangles are supported (triangulate the mesh first)"
        else:
            problem = f"face {k} has {max(int(fcounts[k]) - 1, 0)} vertex indices, expected 3 (file cut off or corrupted?)"
        raise InputError(path, f"line {int(fsel[k]) + 1}: {problem}")
    Ff = _columns(fvals, fcounts, (1, 2, 3))
    if not np.all(Ff == np.round(Ff)):
        k = int(np.argmax((Ff != np.round(Ff)).any(axis=1)))
        raise InputError(path, f"line {int(fsel[k]) + 1}: face {k} has non-integer vertex indices")
    F = Ff.astype(np.int64)
    _check_face_range(path, F, nv, fsel)
    return V, F


# ----------------------------------------------------------------------------------------------
# PLY
# ----------------------------------------------------------------------------------------------

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _ply_header(path: Path, data: bytes):
    if not data.startswith(b"ply"):
        raise InputError(path, "expected a PLY file starting with 'ply'")
    end = data.find(b"end_header")
    if end < 0:
        raise InputError(path, "PLY header has no 'end_header' line (file cut off?)")
    nl = data.find(b"\n", end)
    body_start = len(data) if nl < 0 else nl + 1
    fmt = None
    elements = []  # [name, count, [(name, type) | (name, "list", count_type, item_type)]]
    for raw in data[:end].decode("ascii", "replace").splitlines()[1:]:
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append([words[1], int(words[2]), []])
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
    fmt, elements, body = _ply_header(path, data)
    if fmt == "ascii":
        return _parse_ply_ascii(path, data, elements, body)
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


# ----------------------------------------------------------------------------------------------
# STL
# ----------------------------------------------------------------------------------------------

_STL_RECORD = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")])


def _stl_corners(path: Path, data: bytes) -> np.ndarray:
    """``(m, 3, 3)`` float64 triangle corners of a binary or ASCII STL, in file order."""
    if len(data) >= 84:
        m = int(np.frombuffer(data, dtype="<u4", count=1, offset=80)[0])
        if len(data) == 84 + 50 * m:
            if m == 0:
                raise InputError(path, "STL file has no triangles")
            rec = np.frombuffer(data, dtype=_STL_RECORD, count=m, offset=84)
            C = rec["corners"].astype(np.float64)
            return C
    if not data.lstrip()[:5].lower() == b"solid":
        size_hint = ""
        if len(data) >= 84:
            m = int(np.frombuffer(data, dtype="<u4", count=1, offset=80)[0])
            size_hint = f"; as binary STL its header says {m} triangles = {84 + 50 * m} bytes, the file has {len(data)}"
        raise InputError(path, f"neither an ASCII STL (starting with 'solid') nor a binary STL of consistent size{size_hint}")
    buf = _as_buffer(data)
    starts, ends = _line_table(buf)
    first = _first_nonblank(buf, starts)
    word = buf[np.minimum(first[:, None] + np.arange(7), buf.size - 1)]  # "vertex " at line starts
    lower = word | 0x20
    is_vertex = np.all(lower[:, :6] == np.frombuffer(b"vertex", np.uint8), axis=1) & (word[:, 6] <= 32)
    vlines = np.flatnonzero(is_vertex)
    if vlines.size == 0:
        raise InputError(path, "ASCII STL has no 'vertex x y z' lines")
    try:
        block, bstarts = _select_lines(buf, starts, ends, vlines, blank_at=first[vlines, None] + np.arange(6))
        vals, counts = _numbers(block, np.float64, bstarts)
    except _BadNumbers:
        raise _bad_number_error(path, data, vlines, False, "vertex", keyword=True) from None
    wrong = counts != 3
    if wrong.any():
        k = int(np.argmax(wrong))
        raise InputError(path, f"line {int(vlines[k]) + 1}: vertex with {int(counts[k])} coordinates, expected 3")
    if vlines.size % 3:
        raise InputError(path, f"ASCII STL has {vlines.size} vertex lines, not a multiple of 3 (file cut off?)")
    return vals.reshape(-1, 3, 3)


def _merge_corners(path: Path, C: np.ndarray):
    """Merge exactly equal corners. Returns ``V, F, first`` (corner index of each vertex)."""
    flat = C.reshape(-1, 3) + 0.0  # -0.0 becomes 0.0 so bitwise equality is value equality
    _check_finite(path, flat)
    rows = np.ascontiguousarray(flat).view(np.dtype((np.void, 24))).ravel()
    _, first, inverse = np.unique(rows, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    first = first[order]
    V = flat[first]
    F = rank[inverse.reshape(-1)].reshape(-1, 3).astype(np.int64)
    return V, F, first


# ----------------------------------------------------------------------------------------------
# One mesh file
# ----------------------------------------------------------------------------------------------

class _MeshFile:
    __slots__ = ("path", "V", "F", "stl_first", "obj_tail")

    def __init__(self, path, V, F, stl_first=None, obj_tail=None):
        self.path, self.V, self.F, self.stl_first, self.obj_tail = path, V, F, stl_first, obj_tail


def _read_mesh_file(path: Path, reference: bool = False) -> _MeshFile:
    ext = path.suffix.lower()
    if ext not in MESH_EXTENSIONS:
        raise InputError(path, f"unknown extension {path.suffix!r}; expected one of "
                               f"{', '.join(MESH_EXTENSIONS + ANIMATION_EXTENSIONS)}")
    data = _read_bytes(path)
    if ext == ".obj":
        V, F, tail_start = _parse_obj_with_tail(path, data)
        # A reference keeps its face text so frames sharing it skip parsing their faces.
        tail = _line_end_variants(data[tail_start:]) if reference and tail_start is not None else None
        return _MeshFile(path, V, F, obj_tail=tail)
    elif ext == ".ply":
        V, F = _parse_ply(path, data)
    elif ext == ".off":
        V, F = _parse_off(path, data)
    else:
        V, F, first = _merge_corners(path, _stl_corners(path, data))
        return _MeshFile(path, V, F, first)
    return _MeshFile(path, V, F)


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
    m = _read_mesh_file(path)
    return m.V, m.F


def _stl_frame(ref: _MeshFile, path: Path) -> np.ndarray:
    """Positions of an STL frame numbered like the STL reference (see the module notes)."""
    C = _stl_corners(path, _read_bytes(path)).reshape(-1, 3) + 0.0
    _check_finite(path, C)
    m_ref = ref.F.shape[0]
    if C.shape[0] != 3 * m_ref:
        raise InputError(path, f"{C.shape[0] // 3} triangles, but the reference {ref.path.name} has {m_ref}")
    V = C[ref.stl_first]
    split = np.any(C != V[ref.F.reshape(-1)], axis=1)
    if split.any():
        k = int(np.argmax(split))
        raise InputError(path, f"facet {k // 3}, corner {k % 3}: corners shared in the reference "
                               f"{ref.path.name} have different positions here; not the same connectivity")
    return V


# ----------------------------------------------------------------------------------------------
# Whole-animation formats
# ----------------------------------------------------------------------------------------------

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
        X = nearrigid._validate.as_frames(frames, name="'frames'", min_frames=1)
        F = nearrigid._validate.as_faces(faces, X.shape[1], name="'faces'")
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
            files += _folder_meshes(p)
            folder = p
        elif p.exists():
            files.append(p)
        elif _GLOB_CHARS.search(str(item)):
            hits = [Path(h) for h in glob.glob(str(item)) if Path(h).is_file()]
            known = [h for h in hits if h.suffix.lower() in MESH_EXTENSIONS + ANIMATION_EXTENSIONS]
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
                   workers: int | None = None) -> Animation:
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
    for f, e in zip(files, exts):
        if e not in MESH_EXTENSIONS + ANIMATION_EXTENSIONS:
            raise InputError(f, f"unknown extension {f.suffix!r}; expected one of "
                                f"{', '.join(MESH_EXTENSIONS + ANIMATION_EXTENSIONS)}")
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
    if procs > 1:
        _read_frames_forked(ref, files, frames, progress, procs)
    else:
        for t in range(1, T):
            frames[t] = _frame_positions(ref, files[t])
            if progress is not None:
                progress(t + 1, T)
    log.info("read %d frames of %d vertices from %s in %.2f s%s", T, ref.V.shape[0], source,
             time.perf_counter() - t0, f" ({procs} processes)" if procs > 1 else "")
    return Animation(frames, ref.F, _frame_names(files), source)


# Below these forking costs more than it saves (a few ms: the fork, the child's first touches of
# copy-on-write pages, the tail where one process waits for another's last file). Measured on 2
# cores, serial -> this process + 1 forked reader, medians: lion-poses 4 frames (3 MB) 20.5 ->
# 21.4 ms, 9 frames (7 MB) 35 -> 30 ms; horse-poses (10, 14 MB) 64 -> 51 ms; camel-poses (10,
# 36 MB) 174 -> 121 ms; horse-gallop (48, 35 MB) 341 -> 202 ms; subdivided to 270k faces (640 MB)
# 6-8 -> 3.2 s, to 1.08M faces (2.7 GB) 28 -> 18 s. The OBJ parser does ~130 MB/s.
_FORK_MIN_FILES = 4
_FORK_MIN_BYTES = 4 << 20
_FORK_MAX_PROCESSES = 8


def _can_fork() -> bool:
    return sys.platform.startswith("linux") and hasattr(os, "fork")


def _in_pool_worker() -> bool:
    """Whether this process is a ``multiprocessing`` / ``concurrent.futures`` worker (as in
    ``pipeline.batch``, whose jobs already use every CPU)."""
    mp = sys.modules.get("multiprocessing")  # never imported: not a worker
    return mp is not None and (mp.parent_process() is not None or mp.current_process().daemon)


def _usable_cpus() -> int:
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def _reader_processes(workers, frame_files: Sequence[Path]) -> int:
    """How many processes, this one included, parse ``frame_files`` (1: this one alone)."""
    if len(frame_files) < 2:
        return 1
    if workers is not None:
        n = max(1, int(workers))
        return min(n, len(frame_files)) if n > 1 and _can_fork() else 1
    if len(frame_files) < _FORK_MIN_FILES:
        return 1
    import threading

    # Forking while other threads run can copy a lock they hold; then read here.
    if threading.active_count() > 1 or threading.current_thread() is not threading.main_thread():
        return 1
    n = min(_usable_cpus(), _FORK_MAX_PROCESSES, len(frame_files))
    if n < 2 or not _can_fork() or _in_pool_worker():
        return 1
    size = 0
    for f in frame_files:
        try:
            size += f.stat().st_size
        except OSError:  # the reader says what is wrong with it
            pass
        if size >= _FORK_MIN_BYTES:
            return n
    return 1


def _shared_array(shape: tuple) -> np.ndarray:
    """A zeroed float64 array in anonymous shared memory, written by forked readers in place.

    Once the readers have exited nothing else maps it, so it behaves as any array (a process
    forked later shares it instead of copying it on write; nothing here writes to frames).
    """
    import mmap

    count = int(np.prod(shape))
    return np.frombuffer(mmap.mmap(-1, max(8 * count, 8)), dtype=np.float64, count=count).reshape(shape)


_INDEX = struct.Struct("<q")
_STATUS = struct.Struct("<qq")  # frame index, 1 read / 0 failed


def _read_frames_forked(ref: _MeshFile, files: Sequence[Path], frames: np.ndarray, progress, procs: int) -> None:
    """Fill ``frames[1:]`` (a :func:`_shared_array`) from ``files[1:]``: ``procs - 1`` forked
    readers and this process, each taking the next file when done with its last.

    Notes
    -----
    Files are handed out as 8-byte indices in a pipe written before the forks (every process
    reads the next one; end of file: no more work), and each forked reader writes the positions
    straight into ``frames`` and reports ``(index, ok)`` in 16 bytes on a status pipe, which
    the kernel writes whole. Nothing large crosses a pipe, so a reader killed at any moment
    (out of memory) cannot leave this process waiting: the status pipe ends when the last
    reader has exited, and the files a dead reader had taken are then read here. So are files
    a reader failed on, in order, once all are done: the error raised is exactly the serial
    read's (the first bad file in order). On any exception here the readers are killed.
    """
    T = len(files)
    # At most 512 tokens (4 KiB, the least a pipe holds, so writing them never blocks); longer
    # animations are handed out in blocks of consecutive frames.
    block = -(-(T - 1) // 512)
    token_r, token_w = os.pipe()
    status_r, status_w = os.pipe()
    pids: list[int] = []
    ok = np.zeros(T, dtype=bool)
    ok[0] = True
    failed: list[int] = []
    count = [1]

    def finished(i: int) -> None:
        ok[i] = True
        count[0] += 1
        if progress is not None:
            progress(count[0], T)

    def take_reports(block_until_end: bool) -> None:
        os.set_blocking(status_r, block_until_end)
        while True:
            try:
                data = os.read(status_r, 1024 * _STATUS.size)
            except BlockingIOError:
                return
            if not data:
                return
            for i, good in _STATUS.iter_unpack(data):  # whole records: written <= PIPE_BUF at a time
                if good:
                    finished(i)
                else:
                    failed.append(i)

    try:
        os.write(token_w, b"".join(_INDEX.pack(t) for t in range(1, T, block)))
        os.close(token_w)
        token_w = -1
        parent = os.getpid()
        for _ in range(procs - 1):
            try:
                pid = os.fork()
            except OSError as exc:  # no more processes allowed: read with those there are
                log.debug("fork failed (%s); reading frames with %d processes", exc, len(pids) + 1)
                break
            if pid == 0:  # pragma: no cover - runs in the forked reader, which never returns
                _forked_reader(ref, files, frames, block, token_r, status_r, status_w, parent)
            pids.append(pid)
        os.close(status_w)
        status_w = -1
        while True:
            token = os.read(token_r, _INDEX.size)
            if len(token) < _INDEX.size:
                break
            (start,) = _INDEX.unpack(token)
            for i in range(start, min(start + block, T)):
                try:
                    frames[i] = _frame_positions(ref, files[i])
                except Exception:
                    failed.append(i)
                else:
                    finished(i)
                take_reports(block_until_end=False)
        take_reports(block_until_end=True)
        for pid in pids:
            os.waitpid(pid, 0)
        pids = []
        lost = np.flatnonzero(~ok)  # failed, or taken by a reader that died
        died = np.setdiff1d(lost, failed)
        if died.size:
            log.warning("a process reading frames died (out of memory?); reading its %d frames here", died.size)
        for i in lost.tolist():  # in order: the first bad file raises, as in a serial read
            frames[i] = _frame_positions(ref, files[i])
            finished(i)
    finally:
        for pid in pids:  # only after an exception here
            try:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
            except OSError:
                pass
        for fd in (token_r, token_w, status_r, status_w):
            if fd >= 0:
                os.close(fd)


def _forked_reader(ref, files, frames, block, token_r, status_r, status_w, parent) -> None:
    """The forked reader's life: take files until none are left, report each, exit.

    Leaves with ``os._exit`` whatever happens, as a forked child must: no ``atexit`` handlers,
    no flushing of buffers copied from the parent, no return into the caller's stack.
    """
    code = 1
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
        os.close(status_r)
        if not _die_with_parent(parent):
            return
        while True:
            token = os.read(token_r, _INDEX.size)
            if len(token) < _INDEX.size:
                break
            (start,) = _INDEX.unpack(token)
            for i in range(start, min(start + block, len(files))):
                try:
                    frames[i] = _frame_positions(ref, files[i])
                    good = 1
                except Exception:  # the parent reads it again and raises the error itself
                    good = 0
                os.write(status_w, _STATUS.pack(i, good))
        code = 0
    finally:
        os._exit(code)


def _die_with_parent(parent: int) -> bool:
    """Have the kernel kill this process when ``parent`` exits; False if that cannot be arranged."""
    try:
        import ctypes

        if ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0) != 0:  # PR_SET_PDEATHSIG
            return False
    except Exception:
        return False
    return os.getppid() == parent  # else the parent died before prctl took effect


def _frame_positions(ref: _MeshFile, path: Path) -> np.ndarray:
    """Vertex positions of one frame file, checked against the reference's connectivity."""
    if ref.stl_first is not None and path.suffix.lower() == ".stl":
        return _stl_frame(ref, path)
    if ref.obj_tail is not None and path.suffix.lower() == ".obj":
        # Fast path: the frame's face text is byte for byte the reference's (the usual case for
        # exported animations), so its faces are the reference's; parse only the vertices.
        data = _read_bytes(path)
        V = _obj_frame_vertices(path, data, ref.obj_tail)
        if V is not None and V.shape[0] == ref.V.shape[0]:
            return V
        mesh = _MeshFile(path, *_parse_obj(path, data))
    else:
        mesh = _read_mesh_file(path)
    n = ref.V.shape[0]
    if mesh.V.shape[0] != n:
        raise InputError(path, f"{mesh.V.shape[0]} vertices, but the reference {ref.path.name} has {n}; every "
                               f"frame must have the reference's vertices in the same order")
    if mesh.F.shape != ref.F.shape:
        raise InputError(path, f"{mesh.F.shape[0]} faces, but the reference {ref.path.name} has "
                               f"{ref.F.shape[0]}; every frame must share the reference's connectivity")
    if not np.array_equal(mesh.F, ref.F):
        k = int(np.argmax(np.any(mesh.F != ref.F, axis=1)))
        raise InputError(path, f"face {k} is {tuple(int(i) for i in mesh.F[k])} here but "
                               f"{tuple(int(i) for i in ref.F[k])} in the reference {ref.path.name} "
                               f"(0-based vertex indices); every frame must share the reference's connectivity")
    return mesh.V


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
