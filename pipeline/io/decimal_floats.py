"""Plain decimal numbers (``-0.0227423705``) parsed with numpy, to the same bits as ``np.fromstring``.

Apart from :mod:`pipeline.io.text_scan` because it is arithmetic, not scanning: the frame files of
an animation are mostly vertex coordinates written with 17-20 digits, and ``np.fromstring``
(correctly rounded, digit by digit in C) spends ~350 ns on each: 9 ms of a horse-gallop frame's
25k numbers, three quarters of reading it. Here every number is taken apart at once: its
fraction digits read eight at a time from unaligned 64-bit words (the SWAR digit sum of
fast_float's ``parse_eight_digits_unrolled``), the integer mantissa divided by its power of ten
in x87 extended precision (64-bit significand, one rounding), then rounded to float64. That
double rounding is exact unless the extended result is a float64 midpoint; those numbers, the
few with an exponent and any mantissa over 19 significant digits go to Python's ``float`` (the
same correctly rounded conversion as ``np.fromstring``), one by one. Any text outside the plain
form (no dot, ``nan``, hex, a stray byte) returns ``None``: the caller's ``np.fromstring`` then
parses or refuses it as before. 2.5 ms instead of 9 for a horse frame.
"""

from __future__ import annotations

import re

import numpy as np

# x87 extended precision (x86-64 Linux, macOS Intel): the double-rounding argument below needs a
# 64-bit significand and little-endian words; elsewhere every block goes to np.fromstring.
_USABLE = np.finfo(np.longdouble).nmant == 63 and np.little_endian
#: 10**k is exact in extended precision up to 27 (5**27 < 2**64).
_POW10_EXT = np.array([10**k for k in range(28)], dtype=np.longdouble)
_POW10_U64 = np.array([10**k for k in range(20)], dtype=np.uint64)
_MIDPOINT_BITS, _MIDPOINT = np.uint64(0x7FF), np.uint64(0x400)
_NIBBLES = np.uint64(0x0F0F0F0F0F0F0F0F)
_BYTE_PAIRS, _WORD_PAIRS = np.uint64(0x00FF00FF00FF00FF), np.uint64(0x0000FFFF0000FFFF)
_TIMES_2561, _TIMES_6553601, _TIMES_42949672960001 = np.uint64(2561), np.uint64(6553601), np.uint64(42949672960001)
_SHIFT_8, _SHIFT_16, _SHIFT_32 = np.uint64(8), np.uint64(16), np.uint64(32)
_PAD = 32
_EXPONENT_TOKEN = re.compile(rb"[+-]?\d*\.\d*[eE][+-]?\d+")
#: Numbers left to Python's float one by one, at most one in this many (else np.fromstring).
_MAX_SLOW_SHARE = 16


def _eight_digits(words: np.ndarray, pos: np.ndarray, length: np.ndarray) -> np.ndarray:
    """``(k,) uint64`` value of the ``length`` (0..8) digits at byte ``pos``.

    The little-endian word at ``pos`` is shifted left so the bytes past ``length`` fall out and
    zeros (digit 0 once masked) come in as leading digits; numpy shifts by 64 to 0.
    """
    w = words[pos] << ((8 - length) * 8).astype(np.uint64)
    w &= _NIBBLES
    w *= _TIMES_2561
    w >>= _SHIFT_8
    w &= _BYTE_PAIRS
    w *= _TIMES_6553601
    w >>= _SHIFT_16
    w &= _WORD_PAIRS
    w *= _TIMES_42949672960001
    w >>= _SHIFT_32
    return w


def _plain_layout(b: np.ndarray, starts: np.ndarray, ends: np.ndarray):
    """Dots, signs and exponent positions if every token is ``[+-]digits.digits[e[+-]digits]``, else None.

    One dot per token (the ``k``-th dot inside the ``k``-th token), a sign only first or right
    after an ``e``, digits otherwise: counted, not matched (no loop over tokens). Tokens with an
    ``e`` are checked one by one later (:data:`_EXPONENT_TOKEN`).
    """
    n = starts.size
    low = b < 32
    if np.count_nonzero(low) != np.count_nonzero(b == 10) and (low & (b != 9) & (b != 10) & (b != 13)).any():
        return None  # np.fromstring reads other control bytes its own way
    dots = np.flatnonzero(b == 46)
    if dots.size != n or not ((starts <= dots).all() and (dots < ends).all()):
        return None
    first = b[starts]
    neg = first == 45
    signed = neg | (first == 43)
    exps = np.flatnonzero((b | np.uint8(32)) == 101)
    allowed = np.count_nonzero((b - np.uint8(48)) < np.uint8(10)) + n + np.count_nonzero(signed)
    if exps.size:
        after = b[exps + 1]
        allowed += exps.size + np.count_nonzero((after == 43) | (after == 45))
    if allowed != int((ends - starts).sum()):
        return None
    return dots, neg, signed, exps


#: Numbers parsed at once: the dozen per-number temporaries stay near 30 MB on large frames.
_CHUNK = 1 << 18


def decimal_floats(block: np.ndarray, starts: np.ndarray) -> np.ndarray | None:
    """``(k,) float64`` values of the ``k`` whitespace-separated tokens of ``block``, or None.

    Parameters
    ----------
    block : (L,) uint8
        Text whose bytes <= 0x20 are blanks, ending in a blank.
    starts : (k,) int64
        The first byte of every token, sorted.

    Returns
    -------
    The values, bit for bit those of ``np.fromstring(block.tobytes(), sep=" ")``; None when a
    token is not a plain decimal with a dot (the caller parses the block as before).
    """
    n = starts.size
    if not _USABLE or n == 0 or block[-1] > 32:
        return None
    if n <= _CHUNK:
        return _decimal_block(block, starts)
    out = np.empty(n)
    for a in range(0, n, _CHUNK):
        z = min(a + _CHUNK, n)
        lo = int(starts[a]) if a else 0  # every byte in some chunk, each chunk ending in a blank
        hi = int(starts[z]) if z < n else block.size
        part = _decimal_block(block[lo:hi], starts[a:z] - lo)
        if part is None:
            return None
        out[a:z] = part
    return out


def _decimal_block(b: np.ndarray, starts: np.ndarray) -> np.ndarray | None:
    """:func:`decimal_floats` of one block (ending in a blank)."""
    n = starts.size
    blank = b <= 32
    ends = np.flatnonzero(~blank[:-1] & blank[1:]) + 1
    if ends.size != n:
        return None
    layout = _plain_layout(b, starts, ends)
    if layout is None:
        return None
    dots, neg, signed, exps = layout
    mant = starts + signed
    n_int = dots - mant
    slow = np.zeros(n, dtype=bool)
    frac_end = ends
    if exps.size:  # a few coordinates near zero ("-2.4549499999999999e-05"): Python's float below
        with_exp = np.searchsorted(starts, exps, side="right") - 1
        slow[with_exp] = True
        frac_end = ends.copy()
        frac_end[with_exp] = dots[with_exp] + 1
    n_frac = frac_end - dots - 1
    max_int, max_frac = int(n_int.max()), int(n_frac.max())
    if max_int > 8 or max_frac > 24:
        return None
    slow |= (n_int + n_frac) == 0  # "." or "-.": Python's float refuses them, np.fromstring decides
    pad = np.concatenate((b, np.zeros(_PAD, dtype=np.uint8)))
    words = np.ndarray(shape=(b.size + _PAD - 7,), dtype="<u8", buffer=pad, offset=0, strides=(1,))
    if max_int <= 1:
        int_value = np.where(n_int > 0, b[mant] - np.uint8(48), np.uint8(0)).astype(np.uint64)
    else:
        int_value = _eight_digits(words, mant, n_int)
    frac = _eight_digits(words, dots + 1, np.minimum(n_frac, 8))
    if max_frac > 19:
        # Over 19 fraction digits fit in 64 bits only behind leading zeros: the first eight
        # digits below 10**(27 - n) keep the whole fraction below 10**19.
        too_long = n_frac > 19
        slow |= too_long & ((n_frac > 27) | (frac >= _POW10_U64[np.clip(27 - n_frac, 0, 19)]))
    for k in (8, 16):
        if max_frac <= k:
            break
        more = np.clip(n_frac - k, 0, 8)
        frac *= _POW10_U64[more]
        frac += _eight_digits(words, dots + 1 + k, more)
    slow |= (n_int + n_frac > 19) & (int_value != 0)
    n_frac = np.minimum(n_frac, 27)
    mantissa = int_value * _POW10_U64[np.minimum(n_frac, 19)] + frac  # < 10**19 where not slow
    ext = mantissa.astype(np.longdouble)
    ext /= _POW10_EXT[n_frac]
    # Rounding the extended quotient to float64 is the correct rounding of the exact quotient
    # unless it landed on a float64 midpoint (low 11 of its 64 significand bits 10000000000):
    # any midpoint between the exact value and its extended rounding would be nearer to it.
    slow |= (ext.view(np.uint64)[::2] & _MIDPOINT_BITS) == _MIDPOINT
    out = ext.astype(np.float64)
    np.negative(out, out=out, where=neg)
    return _finish_slow(b, starts, ends, slow, out)


def _finish_slow(b: np.ndarray, starts: np.ndarray, ends: np.ndarray, slow: np.ndarray, out: np.ndarray):
    """``out`` with the ``slow`` tokens parsed by Python's ``float``; None if one is no plain decimal."""
    todo = np.flatnonzero(slow)
    if todo.size == 0:
        return out
    if todo.size * _MAX_SLOW_SHARE > out.size:
        return None
    raw = b.tobytes()
    for i, s, e in zip(todo.tolist(), starts[todo].tolist(), ends[todo].tolist()):
        token = raw[s:e]
        if (b"e" in token or b"E" in token) and not _EXPONENT_TOKEN.fullmatch(token):
            return None
        try:
            out[i] = float(token)
        except ValueError:
            return None
    return out
