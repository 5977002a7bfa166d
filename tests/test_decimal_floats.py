"""pipeline.io.decimal_floats: the vectorised decimal parse gives np.fromstring's bits, or declines.

Every case compares bit patterns (``view(np.int64)``) with ``np.fromstring(..., sep=" ")``, the
parser the readers used alone before; the plain cases also check the fast path took them (it did
not decline), so a parse that always declines fails here.
"""

from __future__ import annotations

from decimal import Decimal, getcontext

import numpy as np
import pytest

from pipeline.io import decimal_floats as df
from pipeline.io.readers import read_mesh
from pipeline.io.text_scan import _numbers, _token_starts


def _block(tokens) -> np.ndarray:
    text = b"".join(t + (b"\n" if i % 3 == 2 else b" ") for i, t in enumerate(tokens)).rstrip() + b"\n"
    return np.frombuffer(text, dtype=np.uint8)


def _fast(block):
    return df.decimal_floats(block, np.flatnonzero(_token_starts(block)))


def _reference(block):
    return np.fromstring(block.tobytes(), dtype=np.float64, sep=" ")


def _assert_same_bits(tokens):
    block = _block(tokens)
    got = _fast(block)
    assert got is not None, "the fast path declined plain decimals"
    want = _reference(block)
    bad = np.flatnonzero(got.view(np.int64) != want.view(np.int64))
    assert bad.size == 0, [(tokens[i], got[i], want[i]) for i in bad[:5]]


def _doubles(rng, n):
    """Doubles over many magnitudes and both signs, as coordinates come."""
    return rng.choice([-1.0, 1.0], n) * rng.uniform(0, 1, n) * 10.0 ** rng.integers(-6, 8, n)


def test_x87_extended_precision_here():
    # The machine the project runs on: without it every block would go to np.fromstring.
    assert df._USABLE


@pytest.mark.parametrize("frac", [1, 6, 10, 16, 17, 19, 20, 22, 24])
def test_fixed_point_forms_match_fromstring(frac):
    rng = np.random.default_rng(frac)
    # Up to 19 significant digits, the fast path's own range: larger magnitudes for short
    # fractions, leading zeros for fractions of 20-24 digits.
    limit = 10.0 ** min(8, 19 - frac)
    x = rng.choice([-1.0, 1.0], 4000) * limit * rng.uniform(0, 1, 4000) ** 3
    _assert_same_bits([(f"%.{frac}f" % v).encode() for v in x])


def test_more_than_19_significant_digits_match_fromstring():
    # Python's float takes these one by one (or np.fromstring the whole block).
    rng = np.random.default_rng(4)
    x = _doubles(rng, 3000)
    tokens = [("%.17f" % v).encode() for v in x]
    block = _block(tokens)
    got = _fast(block)
    assert got is None
    few = [b"72505.74322824613773264", b"-623.54371085750642578"] * 5 + [b"0.5"] * 300
    np.testing.assert_array_equal(_fast(_block(few)).view(np.int64), _reference(_block(few)).view(np.int64))


def test_shortest_and_17_digit_forms_with_exponents_match_fromstring():
    rng = np.random.default_rng(5)
    x = _doubles(rng, 6000).tolist()
    tokens = [repr(v).encode() if "e" not in repr(v) else ("%.17f" % v).encode() for v in x]
    # A few exponents in the block, as OBJ writers print values near zero.
    tokens[::97] = [("%.17e" % v).encode() for v in x[::97]]
    tokens[1::211] = [("%.5E" % v).encode() for v in x[1::211]]
    _assert_same_bits(tokens)


def test_signs_dots_at_either_end_zeros_and_large_mantissas():
    tokens = [b"+1.5", b"-0.0", b"0.0", b"5.", b".5", b"-.25", b"+.75", b"-7.", b"00000001.5000",
              b"9.999999999999999999",   # mantissa 9999999999999999999 > 2**63
              b"0.9223372036854775808", b"0.000000000000000000000001", b"12345678.12345678901",
              b"99999999.99999999999", b"0.000000000000000000000000"] * 30
    _assert_same_bits(tokens)
    got = _fast(_block(tokens))
    assert np.signbit(got[1]) and not np.signbit(got[2])


def test_near_midpoints_of_doubles_match_fromstring(monkeypatch):
    # Decimals within a few units of the 19th digit of the exact midpoint between two doubles:
    # the one place an extended-precision quotient can round the wrong way.
    rng = np.random.default_rng(11)
    getcontext().prec = 80
    tokens = []
    for v in np.abs(_doubles(rng, 3000)):
        lo, hi = Decimal(float(v)), Decimal(float(np.nextafter(v, np.inf)))
        mid = (lo + hi) / 2
        digits = int(rng.integers(17, 20))
        exp = mid.adjusted()
        q = Decimal(1).scaleb(exp - digits + 1)
        for k in (-1, 0, 1):
            d = mid.quantize(q) + k * q
            if d > 0 and -4 <= exp < 8:
                tokens.append(f"{d:f}".encode())
    monkeypatch.setattr(df, "_MAX_SLOW_SHARE", 1)  # many of them are left to Python's float
    _assert_same_bits(tokens)


@pytest.mark.parametrize("bad", [b"1.2.3", b"1-2.0", b"nan", b"inf", b"-inf", b"0x1.8p1", b"1.5e", b"1.5e+",
                                 b"1,5", b"12", b"1e5", b"e1.5", b"+-1.0", b"1.0e5.0", b"1.5x", b"1.5\x01",
                                 b"\xef\xbc\x91.5", b"1.5ee5", b".", b"-.", b"+.e5", b"1.5_0", b"123456789.5",
                                 b"0.0000000000000000000000001"])
def test_anything_but_plain_decimals_is_declined(bad):
    tokens = [b"0.5"] * 300
    tokens[150] = bad
    assert _fast(_block(tokens)) is None


def test_many_slow_numbers_are_declined():
    # More than 1 in 16 numbers for Python's float one by one: np.fromstring is faster.
    tokens = [b"1.5e-05"] * 40 + [b"0.5"] * 300
    assert _fast(_block(tokens)) is None
    tokens = [b"1.5e-05"] * 10 + [b"0.5"] * 300
    np.testing.assert_array_equal(_fast(_block(tokens)), _reference(_block(tokens)))


def test_numbers_uses_it_and_counts_per_line():
    tokens = [("%.17f" % v).encode() for v in np.linspace(-3, 3, 900)]
    block = _block(tokens)
    values, counts = _numbers(block, np.float64)
    np.testing.assert_array_equal(values.view(np.int64), _reference(block).view(np.int64))
    np.testing.assert_array_equal(counts, np.full(300, 3))


def test_obj_reads_the_same_with_and_without_it(tmp_path, monkeypatch):
    rng = np.random.default_rng(2)
    V = _doubles(rng, 1500).reshape(-1, 3)
    text = "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in V.tolist()) + "f 1 2 3\nf 2 3 4\n"
    path = tmp_path / "m.obj"
    path.write_text(text)
    fast_V, F = read_mesh(path)
    monkeypatch.setattr(df, "_USABLE", False)
    slow_V, slow_F = read_mesh(path)
    np.testing.assert_array_equal(fast_V.view(np.int64), slow_V.view(np.int64))
    np.testing.assert_array_equal(fast_V, V)
    np.testing.assert_array_equal(F, slow_F)


def test_large_blocks_in_chunks_give_the_same_bits(monkeypatch):
    rng = np.random.default_rng(8)
    tokens = [("%.17f" % v).encode() for v in rng.uniform(-50, 50, 3000)]
    tokens[::101] = [("%.12e" % v).encode() for v in rng.uniform(-1, 1, len(tokens[::101]))]
    monkeypatch.setattr(df, "_CHUNK", 256)
    _assert_same_bits(tokens)
    tokens[2900] = b"nan"  # in the last chunk: the whole block is declined
    assert _fast(_block(tokens)) is None
    block = _block([b"0.5"] * 600)
    block = np.concatenate((np.frombuffer(b"\x01 ", dtype=np.uint8), block))  # before the first number
    assert _fast(block) is None
