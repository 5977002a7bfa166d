"""nearrigid.rotations.closest_rotation: the polar factor, checked without trusting any one method."""

from __future__ import annotations

import numpy as np
import pytest

from nearrigid.rotations import _svd_rotation, closest_rotation


def _random_rotations(rng, k):
    q = rng.normal(size=(k, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


def _assert_rotations(R):
    I = np.broadcast_to(np.eye(3), R.shape)
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, I, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, rtol=0, atol=1e-12)


def test_rotation_times_stretch_returns_the_rotation():
    """M = R S with S symmetric positive definite: the polar factor is exactly R."""
    rng = np.random.default_rng(1)
    R = _random_rotations(rng, 500)
    A = rng.normal(size=(500, 3, 3))
    S = np.swapaxes(A, 1, 2) @ A + 0.05 * np.eye(3)
    np.testing.assert_allclose(closest_rotation(R @ S), R, rtol=0, atol=1e-10)


@pytest.mark.parametrize("scale", [1e-3, 0.3, 1.0, 4.0])
def test_nearer_than_any_other_rotation(scale):
    """The Frobenius-closest property itself, against many random rotations (reflections included)."""
    rng = np.random.default_rng(2)
    M = np.eye(3) + scale * rng.normal(size=(200, 3, 3))
    R = closest_rotation(M)
    _assert_rotations(R)
    Q = _random_rotations(rng, 300)
    best = np.linalg.norm(R - M, axis=(1, 2))
    others = np.linalg.norm(Q[None] - M[:, None], axis=(2, 3)).min(axis=1)
    assert np.all(best <= others + 1e-12)
    # and it is the sign-fixed SVD's answer
    np.testing.assert_allclose(R, _svd_rotation(M), rtol=0, atol=1e-9)


def test_degenerate_and_extreme_matrices():
    rng = np.random.default_rng(3)
    R0 = _random_rotations(rng, 1)[0]
    cases = np.stack([
        np.eye(3) * 1e-300,               # norm underflows
        np.eye(3) * 1e200,                # cofactors would overflow unscaled
        np.diag([1.0, 1.0, -1.0]),        # a reflection: closest rotation flips the smallest axis
        np.diag([3.0, 2.0, 0.0]),         # singular
        np.zeros((3, 3)),
        R0 * 1e-160,
    ])
    R = closest_rotation(cases)
    _assert_rotations(R)
    np.testing.assert_allclose(R[:3], np.broadcast_to(np.eye(3), (3, 3, 3)), rtol=0, atol=1e-12)
    np.testing.assert_allclose(R[3], np.eye(3), rtol=0, atol=1e-12)
    np.testing.assert_allclose(R[5], R0, rtol=0, atol=1e-12)


def test_shapes_and_inputs_kept():
    rng = np.random.default_rng(4)
    M = np.eye(3) + 0.2 * rng.normal(size=(4, 5, 3, 3))
    M.setflags(write=False)
    keep = M.copy()
    R = closest_rotation(M)
    assert R.shape == (4, 5, 3, 3) and R.flags.c_contiguous and R.dtype == np.float64
    np.testing.assert_array_equal(M, keep)
    np.testing.assert_allclose(closest_rotation(M[1, 2]), R[1, 2], rtol=0, atol=1e-14)
    assert closest_rotation(np.empty((0, 3, 3))).shape == (0, 3, 3)


def test_chunked_threads_give_the_same_values_as_one_thread(monkeypatch):
    import nearrigid.rotations as rotations

    rng = np.random.default_rng(5)
    M = np.eye(3) + 0.4 * rng.normal(size=(3 * rotations.POLAR_CHUNK + 17, 3, 3))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert rotations._threads(4) == 1
    one = closest_rotation(M)
    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    many = closest_rotation(M)
    np.testing.assert_array_equal(one, many)
    np.testing.assert_allclose(one, _svd_rotation(M), rtol=0, atol=1e-9)


@pytest.mark.parametrize("k", [57, 3000])
def test_cofactors_are_each_entrys_two_products_bit_for_bit_and_give_det_times_inverse_transpose(k):
    # Few matrices by gathers, many entry by entry: the same bits either way.
    from nearrigid import rotations

    assert (k <= rotations._COFACTOR_GATHERED) == (k == 57)
    rng = np.random.default_rng(11)
    M = rng.standard_normal((k, 3, 3))
    a = np.ascontiguousarray(M.reshape(-1, 9).T)
    C = rotations._cofactor(a)
    for row, (p, q, r, s) in enumerate(rotations._COFACTOR_TERMS):
        assert (C[row].tobytes() == (a[p] * a[q] - a[r] * a[s]).tobytes())
    want = np.linalg.det(M)[:, None, None] * np.swapaxes(np.linalg.inv(M), 1, 2)
    np.testing.assert_allclose(C.T.reshape(-1, 3, 3), want, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("k", [49, 3000])
def test_gathered_cofactors_give_the_entry_by_entry_bits_in_closest_rotation(monkeypatch, k):
    """Near-singular matrices take the SVD and the rest iterate on a boolean-indexed subset (another
    memory layout, which the einsum after each cofactor step sums in): gathered or entry by entry,
    the rotations are the same bits."""
    import nearrigid.rotations as rot

    rng = np.random.default_rng(k)
    M = rng.normal(size=(k, 3, 3)) + 3 * np.eye(3)
    M[::17] = rng.normal(size=(3, 3)) * [1, 1, 1e-9]
    monkeypatch.setattr(rot, "_COFACTOR_GATHERED", 4096)
    fast = closest_rotation(M)
    monkeypatch.setattr(rot, "_COFACTOR_GATHERED", 0)
    slow = closest_rotation(M)
    np.testing.assert_array_equal(fast.view(np.int64), slow.view(np.int64))


def _fresh_array_polar(X):
    """The Newton loop as first written, a new array per operation: the reference for the bits."""
    from nearrigid import rotations as rot

    a = np.ascontiguousarray(X.reshape(-1, 9).T)
    norm = np.sqrt(np.einsum("ik,ik->k", a, a))
    Y = a / norm
    C = rot._cofactor(Y)
    d = np.einsum("ik,ik->k", Y[:3], C[:3])
    newton = d > rot.POLAR_MIN_DET
    if not newton.all():  # a boolean subset has another layout, whose einsum sums differ
        Y, C, d = Y[:, newton], C[:, newton], d[newton]
    for _ in range(rot.POLAR_MAX_ITERATIONS):
        z = 1.0 / np.cbrt(d)
        Y_next = C * (0.5 / (z * d)) + (0.5 * z) * Y
        step = np.abs(Y_next - Y).max()
        Y = Y_next
        if step < 1e-15:
            break
        C = rot._cofactor(Y)
        d = np.einsum("ik,ik->k", Y[:3], C[:3])
    return Y.T.reshape(-1, 3, 3), newton


@pytest.mark.parametrize("k", [49, 3000])
@pytest.mark.parametrize("flat", [False, True])
def test_reused_buffers_give_the_fresh_arrays_bits(monkeypatch, k, flat):
    """The loop writes into buffers in the iterate's layout (C order, or the boolean subset's when
    some matrices take the SVD) and each chunk into its slice of the output: the same rounding as
    a new array per operation."""
    from nearrigid import rotations as rot

    rng = np.random.default_rng(k + flat)
    M = 0.5 * rng.normal(size=(k, 3, 3)) + 3 * np.eye(3)
    if flat:
        M[::13] = rng.normal(size=(3, 3)) * [1, 1, 1e-9]
    monkeypatch.setattr(rot, "POLAR_CHUNK", 1024)  # three chunks of 3000, on threads if there are cores
    got = closest_rotation(M)
    for a in range(0, k, 1024):
        want, newton = _fresh_array_polar(M[a:a + 1024])
        assert newton.all() != flat
        np.testing.assert_array_equal(got[a:a + 1024][newton], want)
        np.testing.assert_array_equal(got[a:a + 1024][~newton], _svd_rotation(M[a:a + 1024][~newton]))
    a = np.ascontiguousarray(M.reshape(-1, 9).T)
    out = np.full_like(a, np.nan)
    assert rot._cofactor(a, out=out) is out
    np.testing.assert_array_equal(out, rot._cofactor(a))
