"""Per-face rotations blended across part boundaries (nearrigid.transfer.smooth_rotations)."""

from __future__ import annotations

import numpy as np
import pytest

from nearrigid import InputError
from nearrigid.transfer.smooth_rotations import smooth_rotations


def rotation_z(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def strip(n=20):
    """A flat strip of 2n triangles along x, unit squares split on the diagonal."""
    x = np.arange(n + 1, dtype=float)
    V = np.concatenate([np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1),
                        np.stack([x, np.ones_like(x), np.zeros_like(x)], 1)])
    i = np.arange(n)
    top = i + n + 1
    F = np.concatenate([np.stack([i, i + 1, top + 1], 1), np.stack([i, top + 1, top], 1)]).astype(np.int64)
    cell = np.concatenate([i, i])  # the square each face lies in
    return V, F, cell


def angle(R):
    return np.degrees(np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


def test_blends_a_jump_across_one_ring_and_keeps_the_rest():
    V, F, cell = strip()
    left = cell < 10
    R = np.where(left[:, None, None], np.eye(3), rotation_z(np.deg2rad(40.0)))
    before = R.copy()
    out = smooth_rotations(V, F, R, steps=1)
    np.testing.assert_array_equal(R, before)  # input untouched
    np.testing.assert_allclose(np.einsum("fij,fkj->fik", out, out), np.broadcast_to(np.eye(3), out.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(out), 1.0, atol=1e-12)
    # One round reaches the faces sharing a vertex with the other side: squares 9 and 10, and
    # through a vertex on x = 9 / x = 11 also squares 8 and 11 (the diagonals). Beyond: exact.
    far = (cell < 8) | (cell > 11)
    np.testing.assert_array_equal(out[far], R[far])
    a = angle(out)
    near = (cell >= 9) & (cell <= 10)
    assert np.all((a[near] > 1.0) & (a[near] < 39.0)), a[near]
    # Same-axis rotations blend along that axis, and the angle grows from left to right.
    np.testing.assert_allclose(out[:, 2], np.broadcast_to([0.0, 0.0, 1.0], (len(F), 3)), atol=1e-12)
    mean_by_cell = np.bincount(cell, a) / np.bincount(cell)
    assert np.all(np.diff(mean_by_cell) >= -1e-9), mean_by_cell
    assert mean_by_cell[9] < 20.0 < mean_by_cell[10]


def test_more_steps_spread_further_and_zero_steps_copies():
    V, F, cell = strip()
    R = np.where((cell < 10)[:, None, None], np.eye(3), rotation_z(np.deg2rad(30.0)))
    np.testing.assert_array_equal(smooth_rotations(V, F, R, steps=0), R)
    changed = [np.flatnonzero(np.abs(smooth_rotations(V, F, R, steps=k) - R).max(axis=(1, 2)) > 0).size for k in (1, 2, 3)]
    assert changed[0] < changed[1] < changed[2], changed


def test_constant_field_is_returned_unchanged():
    V, F, _ = strip()
    R = np.broadcast_to(rotation_z(1.0), (len(F), 3, 3))
    np.testing.assert_array_equal(smooth_rotations(V, F, R), R)


def test_bad_rotations_are_refused():
    V, F, _ = strip()
    with pytest.raises(InputError, match="rotations"):
        smooth_rotations(V, F, np.zeros((len(F) - 1, 3, 3)))
    with pytest.raises(InputError, match="steps"):
        smooth_rotations(V, F, np.broadcast_to(np.eye(3), (len(F), 3, 3)), steps=-1)
