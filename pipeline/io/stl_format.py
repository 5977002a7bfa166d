"""STL (binary and ASCII) as a per-frame mesh format: :func:`_stl_corners`, each facet's three corners.

Read through :mod:`pipeline.io.mesh_formats`, which merges the corners into vertices; the shared
scanning and checks are :mod:`pipeline.io.text_scan`'s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .text_scan import (
    _BOM,
    _as_buffer,
    _bad_number_error,
    _BadNumbers,
    _clean_text,
    _first_nonblank,
    _first_tokens,
    _line_table,
    _numbers,
    _select_lines,
    _token_text,
)

_STL_RECORD = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")])
#: An ASCII STL's statements, by their first word (any case): one facet is the 7 after ``solid``.
_WORDS = np.array([b"solid", b"endsolid", b"facet", b"outer", b"vertex", b"endloop", b"endfacet"], dtype="S16")
_FACET = np.array([2, 3, 4, 4, 4, 5, 6])


def _binary_hint(data: bytes) -> str:
    if len(data) < 84:
        return ""
    m = int(np.frombuffer(data, dtype="<u4", count=1, offset=80)[0])
    return f"; as binary STL its header says {m} triangles = {84 + 50 * m} bytes, the file has {len(data)}"


def _stl_corners(path: Path, data: bytes) -> np.ndarray:
    """``(m, 3, 3)`` float64 triangle corners of a binary or ASCII STL, in file order."""
    if len(data) >= 84:
        m = int(np.frombuffer(data, dtype="<u4", count=1, offset=80)[0])
        if len(data) == 84 + 50 * m:
            if m == 0:
                raise InputError(path, "STL file has no triangles")
            rec = np.frombuffer(data, dtype=_STL_RECORD, count=m, offset=84)
            return rec["corners"].astype(np.float64)
    if not data.removeprefix(_BOM).lstrip()[:5].lower() == b"solid":
        raise InputError(path, "neither an ASCII STL (starting with 'solid') nor a binary STL of consistent "
                               f"size{_binary_hint(data)}")
    try:
        text = _clean_text(path, data)
    except InputError as exc:  # a binary STL whose header says 'solid', cut off?
        raise InputError(path, f"neither an ASCII STL ({exc.problem}) nor a binary STL of consistent "
                               f"size{_binary_hint(data)}") from None
    return _ascii_corners(path, text)


def _ascii_statements(path: Path, buf: np.ndarray, first: np.ndarray) -> np.ndarray:
    """Indices of the ``vertex`` lines, once every line is checked to be where an ASCII STL has it.

    Outside ``solid`` / ``endsolid`` the lines must repeat ``facet normal``, ``outer loop``,
    three ``vertex``, ``endloop``, ``endfacet``: a vertex line lost to a stray byte would
    otherwise shift every later corner into the wrong triangle.
    """
    lines = np.flatnonzero(buf[first] != 10)
    tokens = np.char.lower(_first_tokens(buf, first[lines]))
    code = np.full(tokens.size, -1)
    for i, word in enumerate(_WORDS):  # 7 words, not lines
        code[tokens == word] = i
    unknown = code < 0
    if unknown.any():
        k = int(lines[np.argmax(unknown)])
        raise InputError(path, f"line {k + 1}: {_token_text(buf, int(first[k]))} is not an ASCII STL statement "
                               f"(solid, facet, outer, vertex, endloop, endfacet, endsolid)")
    body = code >= 2
    seq = code[body]
    expect = np.resize(_FACET, seq.size)
    wrong = np.flatnonzero(seq != expect)
    if wrong.size or seq.size % 7:
        if not wrong.size:
            raise InputError(path, f"ends inside a facet, before its '{_WORDS[_FACET[seq.size % 7]].decode()}' "
                                   f"line (file cut off?)")
        i = int(wrong[0])
        raise InputError(path, f"line {int(lines[body][i]) + 1}: expected '{_WORDS[expect[i]].decode()}' (a facet "
                               f"is facet, outer loop, 3 vertex, endloop, endfacet; cut off or corrupted?)")
    return lines[body][seq == 4]


def _ascii_corners(path: Path, data: bytes) -> np.ndarray:
    buf = _as_buffer(data)
    starts, ends = _line_table(buf)
    first = _first_nonblank(buf, starts)
    vlines = _ascii_statements(path, buf, first)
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
    return vals.reshape(-1, 3, 3)
