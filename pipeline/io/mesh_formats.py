"""The per-frame mesh formats (OBJ, PLY, OFF, STL) and the reading of one frame file.

What each format accepts is described in :mod:`pipeline.io.readers`, which finds and orders the files
and is what callers use; this module parses them, with two shortcuts for the frames of one
animation: an OBJ frame whose face text is the reference's has only its vertex lines parsed, and
an STL frame reuses the reference's merge of corners into vertices (:func:`_frame_positions`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .ply_format import _parse_ply
from .stl_format import _stl_corners
from .text_scan import (
    _HASH,
    _NL,
    _as_buffer,
    _bad_number_error,
    _BadNumbers,
    _blank_comments,
    _check_face_range,
    _check_finite,
    _clean_text,
    _columns,
    _count_per_line,
    _first_nonblank,
    _first_tokens,
    _line_table,
    _lines_numbers,
    _nonblank_lines,
    _numbers,
    _parse,
    _read_bytes,
    _select_lines,
    non_triangle_problem,
    _token_starts,
    _token_text,
)

#: Per-frame mesh formats read from folders, globs and lists.
MESH_EXTENSIONS = (".obj", ".ply", ".off", ".stl")
#: Whole-animation formats.
ANIMATION_EXTENSIONS = (".npz", ".pc2")

_SLASH = 47


# ----------------------------------------------------------------------------------------------
# OBJ
# ----------------------------------------------------------------------------------------------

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


#: Every statement of the OBJ specification (Wavefront's Appendix B1, superseded ones included).
_OBJ_STATEMENTS = np.array(
    b"v vt vn vp cstype deg bmat step p l f curv curv2 surf parm trim hole scrv sp end con g s mg o "
    b"bevel c_interp d_interp lod usemtl mtllib shadow_obj trace_obj ctech stech maplib usemap call csh "
    b"bsp bzp cdc cdp res".split(), dtype="S16")
_VT_VN_VP = np.frombuffer(b"tnp", dtype=np.uint8)
_ONE_LETTER = np.frombuffer(b"plgso", dtype=np.uint8)


def _obj_lines(path: Path, buf: np.ndarray):
    """Line table of an OBJ buffer and the indices of its ``v`` and ``f`` lines.

    Any line that is not blank, a ``#`` comment or a statement of the specification is refused
    (:func:`_unknown_statement`): a vertex line hidden behind a byte-order mark, a zero-width
    space or an uppercase ``V`` would shift every later face index.
    """
    starts, ends = _line_table(buf)
    first = _first_nonblank(buf, starts)
    c0 = buf[first]
    c1 = buf[np.minimum(first + 1, buf.size - 1)]
    one_letter = c1 <= 32  # "v " / "f " but not "vt", "vn", "fo"
    is_v = (c0 == ord("v")) & one_letter
    is_f = (c0 == ord("f")) & one_letter
    other = np.flatnonzero(~(is_v | is_f) & (c0 != _NL) & (c0 != _HASH))
    if other.size:  # the common ones ("vt ", "vn ", "g ", "s ", "o " ...) by their first bytes, the rest by token
        c2 = buf[np.minimum(first[other] + 2, buf.size - 1)]
        vx = (c0[other] == ord("v")) & np.isin(c1[other], _VT_VN_VP) & (c2 <= 32)
        other = other[~(vx | (np.isin(c0[other], _ONE_LETTER) & one_letter[other]))]
    if other.size:
        known = np.isin(_first_tokens(buf, first[other]), _OBJ_STATEMENTS)
        if not known.all():
            k = int(other[np.argmin(known)])
            raise InputError(path, _unknown_statement(k, buf, int(first[k])))
    return starts, ends, first, np.flatnonzero(is_v), np.flatnonzero(is_f)


def _unknown_statement(k: int, buf: np.ndarray, start: int) -> str:
    """The refusal of OBJ line ``k`` (0-based), whose first token starts at ``start``."""
    token = _token_text(buf, start)
    word = token[1:-1]
    if word.lower().encode() in _OBJ_STATEMENTS.tolist():
        hint = f"keywords are lowercase ({word.lower()!r}); Blender and trimesh skip this line"
    elif not word.isascii() or "\\x" in word or "\\u" in word:
        hint = "it holds non-ASCII bytes (a byte-order mark, zero-width or non-breaking space?)"
    else:
        hint = "not a statement of the OBJ format (a line cut, glued or corrupted?)"
    return f"line {k + 1}: unknown OBJ statement {token}; {hint}"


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
    """``V, F`` and the face tail: the text from the first ``f`` line on, if no ``v`` line follows it.

    Two files with the same tail and no face line before it have the same faces (relative
    indices included, once their vertex counts agree): :func:`_obj_frame_vertices` then parses
    only the vertices of a frame.
    """
    data = _clean_text(path, data)
    buf = _as_buffer(data)
    starts, ends, first, vlines, flines = _obj_lines(path, buf)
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
        raise InputError(path, f"line {int(flines[k]) + 1}: face with {non_triangle_problem(int(counts[k]))}")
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
    tail = data[int(starts[flines[0]]):] if vlines[-1] < flines[0] else None
    return V, np.ascontiguousarray(F), tail


def _line_end_variants(tail: bytes) -> tuple:
    """``tail`` as it is, with ``\\r\\n`` line ends and with ``\\n`` ones (blanks to the parser)."""
    lf = tail.replace(b"\r\n", b"\n")
    return tuple(dict.fromkeys((tail, lf, lf.replace(b"\n", b"\r\n"))))


def _obj_frame_vertices(path: Path, data: bytes, tails: tuple):
    """Vertices of an OBJ frame that ends with one of the reference's face ``tails``, else None.

    Only the part before the tail is parsed; it must hold no face line. Errors in it are
    reported with the same line numbers as a full parse (it is a prefix of the file).
    """
    data = _clean_text(path, data)
    for tail in tails:
        cut = len(data) - len(tail)
        if cut > 0 and data[cut - 1] == _NL and data.endswith(tail):
            break
    else:
        return None
    head = data[:cut]
    buf = np.frombuffer(head, dtype=np.uint8)
    starts, ends, first, vlines, flines = _obj_lines(path, buf)
    if flines.size or vlines.size == 0:
        return None
    return _obj_vertices(path, data, buf, starts, ends, first, vlines)


# ----------------------------------------------------------------------------------------------
# OFF
# ----------------------------------------------------------------------------------------------

def _off_header(path: Path, buf, starts, ends, lines) -> tuple[int, int, int]:
    """The vertex and face counts of an OFF header and the index of its first data line."""
    if lines.size == 0:
        raise InputError(path, "empty file (blanks and comments only)")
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
    return nv, nf, body


def _parse_off(path: Path, data: bytes) -> tuple[np.ndarray, np.ndarray]:
    data = _clean_text(path, data)
    buf = _as_buffer(data)
    if (buf == _HASH).any():
        buf = _blank_comments(buf)
    starts, ends, lines = _nonblank_lines(buf)
    nv, nf, body = _off_header(path, buf, starts, ends, lines)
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
# STL
# ----------------------------------------------------------------------------------------------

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
# One frame file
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
        V, F, tail = _parse_obj_with_tail(path, data)
        # A reference keeps its face text so frames sharing it skip parsing their faces.
        tail = _line_end_variants(tail) if reference and tail is not None else None
        return _MeshFile(path, V, F, obj_tail=tail)
    elif ext == ".ply":
        V, F = _parse_ply(path, data)
    elif ext == ".off":
        V, F = _parse_off(path, data)
    else:
        V, F, first = _merge_corners(path, _stl_corners(path, data))
        return _MeshFile(path, V, F, first)
    return _MeshFile(path, V, F)


def _stl_frame(ref: _MeshFile, path: Path) -> np.ndarray:
    """Positions of an STL frame numbered like the STL reference (see the ``.stl`` notes in :mod:`pipeline.io.readers`)."""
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
