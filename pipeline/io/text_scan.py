"""Vectorised scanning of mesh files' bytes, and the checks and error messages every reader shares.

Apart from :mod:`pipeline.io.mesh_formats` because it knows no format: it turns a file's bytes into
line tables and columns of numbers with numpy (no Python loop over lines), and only on the error
path goes back to the text to name the line and the token at fault. Bytes <= 0x20 (space, tab,
``\\r``, ``\\n``, ...) are whitespace; every block ends with ``b"\\n"``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..errors import InputError
from .decimal_floats import decimal_floats

_NL = 10
_HASH = 35
#: Below this many numbers np.fromstring alone is as fast as the vectorised decimal parse.
_DECIMAL_MIN_TOKENS = 256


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


_BOM = b"\xef\xbb\xbf"
_UTF16_BOMS = (b"\xff\xfe", b"\xfe\xff")
_CONTROL_NAMES = {0: "NUL", 26: "SUB (DOS end of file)", 27: "ESC"}


def _line_of(data: bytes, pos: int) -> int:
    """1-based line number of byte ``pos`` (error path only)."""
    return data.count(b"\n", 0, pos) + 1


def _clean_text(path, data: bytes) -> bytes:
    """A text format's bytes as the scanners read them: the same length, so positions keep their lines.

    A leading UTF-8 byte-order mark becomes blanks; a carriage return not followed by ``\\n``
    (classic Mac or mixed line ends) becomes ``\\n`` (so ``\\r``, ``\\n`` and ``\\r\\n`` each
    end one line). Any other control byte than tab, ``\\n`` and ``\\r`` (NUL, ...) and UTF-16
    text are refused naming the line: the scanners treat every byte <= 0x20 as a blank, so a
    NUL would otherwise split or hide tokens.
    """
    if data[:2] in _UTF16_BOMS:
        raise InputError(path, "UTF-16 text (it starts with a UTF-16 byte-order mark); save it as UTF-8 or ASCII")
    buf = np.frombuffer(data, dtype=np.uint8)
    low = buf < 32
    lone = np.zeros(0, dtype=np.int64)
    if np.count_nonzero(low) != np.count_nonzero(buf == _NL):  # tabs, CRs or worse: the rare, slower look
        bad = np.flatnonzero(low & (buf != 9) & (buf != _NL) & (buf != 13))
        if bad.size:
            byte = int(buf[bad[0]])
            name = _CONTROL_NAMES.get(byte, f"0x{byte:02x}")
            raise InputError(path, f"line {_line_of(data, int(bad[0]))}: control byte {name} in a text file "
                                   f"(binary, damaged or not fully written?)")
        cr = np.flatnonzero(buf == 13)
        lone = cr[(buf[np.minimum(cr + 1, buf.size - 1)] != _NL) | (cr + 1 == buf.size)]
    if not data.startswith(_BOM) and not lone.size:
        return data
    out = bytearray(data)
    if data.startswith(_BOM):
        out[:3] = b"   "
    np.frombuffer(out, dtype=np.uint8)[lone] = _NL
    return bytes(out)


def _first_tokens(buf: np.ndarray, first: np.ndarray, width: int = 16) -> np.ndarray:
    """The first token of each line (at ``first``) as ``S{width}`` strings; longer tokens end in ``b"~"``.

    Vectorised: a ``(lines, width + 1)`` window of bytes, cut at the first blank. Lines must
    end in ``\\n`` inside ``buf`` (so the window stops at the buffer's last byte).
    """
    window = buf[np.minimum(first[:, None] + np.arange(width + 1), buf.size - 1)]
    cut = np.cumsum(window <= 32, axis=1) > 0
    window[cut] = 0
    window[~cut[:, width], width - 1] = ord("~")  # no blank within width bytes: too long for a keyword
    return np.ascontiguousarray(window[:, :width]).view(f"S{width}").ravel()


def _token_text(buf: np.ndarray, start: int) -> str:
    """The token at ``start``, printable (non-ASCII escaped, at most 40 characters); error path only."""
    end = start
    while end < buf.size and buf[end] > 32 and end - start < 40:
        end += 1
    return ascii(buf[start:end].tobytes().decode("utf-8", "backslashreplace"))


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
    values = None
    if dtype == np.float64 and tokens.size >= _DECIMAL_MIN_TOKENS:
        values = decimal_floats(block, tokens)  # None: not all plain decimals, parsed below
    if values is None:
        values = _parse(block, dtype, tokens.size)
    return values, _count_per_line(tokens, line_starts)


def _lines_numbers(buf, starts, ends, lines) -> tuple[np.ndarray, np.ndarray]:
    """Floats on the given lines and their count per line."""
    block, line_starts = _select_lines(buf, starts, ends, lines)
    return _numbers(block, np.float64, line_starts)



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



def _nonblank_lines(buf: np.ndarray):
    """``starts, ends`` of every line and the indices of the lines holding any token."""
    starts, ends = _line_table(buf)
    counts = _count_per_line(np.flatnonzero(_token_starts(buf)), starts)
    return starts, ends, np.flatnonzero(counts > 0)



def non_triangle_problem(c: int) -> str:
    """What is wrong with a face of ``c`` corners, after "face ... has": the readers take triangles only.

    More than 3: the mesh needs triangulating (we never triangulate it ourselves, so labels line
    up with the file's faces); fewer: the file is cut off or corrupted.
    """
    if c > 3:
        return f"{c} vertices; only triangles are supported (triangulate the mesh first)"
    return f"{c} vertices, expected 3 (file cut off or corrupted?)"
