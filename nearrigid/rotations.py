"""Closest rotations and rotation averages (Moakher 2002, the paper's [24])."""

from __future__ import annotations

import numpy as np

#: Newton's polar iteration is used where ``det(M) > POLAR_MIN_DET * ||M||_F^3``; flatter,
#: singular or reflecting matrices go to the SVD, whose sign fix handles them.
POLAR_MIN_DET = 1e-6
POLAR_MAX_ITERATIONS = 20
#: Matrices per chunk of the iteration (and per thread task).
POLAR_CHUNK = 32768
#: Up to this many matrices the cofactors are formed by gathers (see :func:`_cofactor`).
_COFACTOR_GATHERED = 2048


def _svd_rotation(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d[d == 0] = 1.0
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def _cofactor(a: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Cofactor matrices ``det(X) X^{-T}`` of ``a (9, k)``, the row-major entries of ``k`` matrices.

    On up to ``_COFACTOR_GATHERED`` matrices (a part search's fits: a few hundred, where the
    operations' overhead, not their arithmetic, is the cost) all nine entries in two gathers and
    two operations; on more, entry by entry, without the ``(18, k)`` temporaries (per thread).
    Either way each entry is ``a[p] a[q] - a[r] a[s]``, rounded the same.
    """
    if a.shape[1] <= _COFACTOR_GATHERED:
        products = a[_COFACTOR_LEFT] * a[_COFACTOR_RIGHT]  # rows 0-8: a[p] a[q], rows 9-17: a[r] a[s]
        # In a's layout (empty_like), as entry by entry: the einsum after it sums in that layout's
        # order, so another layout (the gather's C order for a Fortran-ordered subset) changes bits.
        return np.subtract(products[:9], products[9:], out=np.empty_like(a) if out is None else out)
    if out is None:
        out = np.empty_like(a)
    tmp = np.empty_like(a[0])
    for row, (p, q, r, s) in enumerate(_COFACTOR_TERMS):
        np.multiply(a[p], a[q], out=out[row])
        np.multiply(a[r], a[s], out=tmp)
        out[row] -= tmp
    return out


#: Entry ``row`` of the cofactor matrix is ``a[p] a[q] - a[r] a[s]`` (row-major 3x3 indices).
_COFACTOR_TERMS = (
    (4, 8, 5, 7), (5, 6, 3, 8), (3, 7, 4, 6),
    (2, 7, 1, 8), (0, 8, 2, 6), (1, 6, 0, 7),
    (1, 5, 2, 4), (2, 3, 0, 5), (0, 4, 1, 3),
)
_COFACTOR_LEFT = np.array([t[0] for t in _COFACTOR_TERMS] + [t[2] for t in _COFACTOR_TERMS])
_COFACTOR_RIGHT = np.array([t[1] for t in _COFACTOR_TERMS] + [t[3] for t in _COFACTOR_TERMS])


def closest_rotation(M) -> np.ndarray:
    """Rotation nearest in Frobenius norm to each ``M`` (polar decomposition), ``(..., 3, 3)``.

    Notes
    -----
    Moakher's projected arithmetic mean of rotations is the closest rotation to their arithmetic
    mean; applied to an (area-weighted) mean of deformation gradients it gives the rotation part
    of the average deformation of a region (Lee et al. 2006, Sec. 3.2, step 3).

    For ``det(M) > 0`` the closest rotation is the orthogonal polar factor, computed by Newton's
    iteration ``X <- (z X + X^{-T} / z) / 2`` with determinant scaling ``z = |det X|^{-1/3}``
    (Higham, *Functions of Matrices*, Sec. 8.6), vectorised with cofactors instead of one LAPACK
    call per matrix: ~8x faster than batched SVD on ``(49, 3000, 3, 3)`` gradients, equal to
    1e-13. Matrices with ``det(M) <= POLAR_MIN_DET ||M||^3`` (reflections, near-singular) take the
    sign-fixed SVD: ``U diag(1, 1, det(U V^T)) V^T``.
    """
    M = np.asarray(M, dtype=np.float64)
    shape = M.shape
    X = M.reshape(-1, 3, 3)
    if X.shape[0] == 0:
        return np.empty(shape)
    # Fixed chunks, so the values (the iteration stops per chunk) never depend on the thread
    # count; numpy releases the GIL in these elementwise kernels, so chunks run in parallel:
    # (49, 3000) gradients take 0.11 s on 2 cores instead of 0.20 s.
    out = np.empty(X.shape)
    starts = range(0, X.shape[0], POLAR_CHUNK)
    n_threads = _threads(len(starts))

    def one(a: int) -> None:  # each chunk into its slice of the output: no concatenated copy
        _polar(X[a:a + POLAR_CHUNK], out=out[a:a + POLAR_CHUNK])

    if n_threads > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(n_threads) as pool:
            list(pool.map(one, starts))
    else:
        for a in starts:
            one(a)
    return out.reshape(shape)


def _threads(n_chunks: int) -> int:
    """Threads for ``n_chunks`` chunks: the usable CPUs, at most 4, at most the chunks, and at
    most ``OMP_NUM_THREADS`` when set (as ``nearrigid batch`` sets it per worker)."""
    if n_chunks < 2:
        return 1
    import os

    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    try:
        cap = int(os.environ.get("OMP_NUM_THREADS", "") or cpus)
    except ValueError:
        cap = cpus
    return max(1, min(cpus, cap, 4, n_chunks))


def _polar(X: np.ndarray, out: np.ndarray) -> None:
    """:func:`closest_rotation` of ``X (k, 3, 3)``, ``k >= 1``, in this thread, into ``out (k, 3, 3)``."""
    shape = X.shape
    Y = np.array(X.reshape(-1, 9).T, order="C")  # a copy (never X's memory), scaled in place
    norm = np.sqrt(np.einsum("ik,ik->k", Y, Y))
    # Unit norm first, so the cofactors' products of entries can neither overflow nor underflow.
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(Y, norm, out=Y)
    C = _cofactor(Y)
    d = np.einsum("ik,ik->k", Y[:3], C[:3])
    newton = d > POLAR_MIN_DET
    every = bool(newton.all())
    if not every:
        Y, C, d = Y[:, newton], C[:, newton], d[newton]
    # One buffer in Y's layout, as the steps' own results would be, and C's own once it is used:
    # a fresh array per operation costs more than the operation on a few hundred matrices, and
    # page faults on 32768.
    Y_next = np.empty_like(Y)
    for _ in range(POLAR_MAX_ITERATIONS):
        if Y.shape[1] == 0:
            break
        z = 1.0 / np.cbrt(d)
        # X^{-T} = C / det(X)
        np.multiply(C, 0.5 / (z * d), out=Y_next)
        Y_next += np.multiply(0.5 * z, Y, out=C)
        step = np.maximum.reduce(np.abs(np.subtract(Y_next, Y, out=C), out=C), axis=None)
        Y, Y_next = Y_next, Y
        if step < 1e-15:
            break
        C = _cofactor(Y, out=C)
        d = np.einsum("ik,ik->k", Y[:3], C[:3])
    if every:
        out[...] = Y.T.reshape(shape)
    else:
        out[newton] = Y.T.reshape(-1, 3, 3)
        out[~newton] = _svd_rotation(X[~newton])


def matrix_quaternions(R) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` as ``(x, y, z, w)`` (glTF's order) of rotations ``R (..., 3, 3)``.

    Notes
    -----
    Shepperd's method: the quaternion's largest component is found from the trace and the
    diagonal and the others are divided by it, so no case loses precision near 180 degrees.
    The sign is chosen with ``w >= 0``; :func:`continuous_quaternions` makes a sequence smooth.
    """
    R = np.asarray(R, dtype=np.float64)
    shape = R.shape[:-2]
    M = R.reshape(-1, 3, 3)
    m00, m11, m22 = M[:, 0, 0], M[:, 1, 1], M[:, 2, 2]
    big = np.stack([m00 + m11 + m22, m00, m11, m22], axis=1)
    case = np.argmax(big, axis=1)
    q = np.empty((len(M), 4))
    # Each case's largest component is sqrt(1 + 2 big - trace) / 2; the others follow from sums
    # and differences of the off-diagonal entries.
    s = 2.0 * np.sqrt(np.maximum(1.0 + 2.0 * big[np.arange(len(M)), case] - big[:, 0], 1e-300))
    d21, d02, d10 = M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]
    a01, a02, a12 = M[:, 0, 1] + M[:, 1, 0], M[:, 0, 2] + M[:, 2, 0], M[:, 1, 2] + M[:, 2, 1]
    cols = {  # case -> (x, y, z, w) numerators, the largest one being s^2 / 4
        0: (d21, d02, d10, 0.25 * s * s),
        1: (0.25 * s * s, a01, a02, d21),
        2: (a01, 0.25 * s * s, a12, d02),
        3: (a02, a12, 0.25 * s * s, d10),
    }
    for c, comps in cols.items():  # four cases, each vectorised
        sel = case == c
        if sel.any():
            q[sel] = np.stack([v[sel] for v in comps], axis=1) / s[sel, None]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q.reshape(*shape, 4)


def continuous_quaternions(q, axis: int = -2) -> np.ndarray:
    """Flip signs along ``axis`` (the sequence axis of ``q (..., 4)``) so neighbours have ``dot >= 0``.

    ``q`` and ``-q`` are the same rotation, but spherical interpolation between keys goes the
    long way round when their dot product is negative.
    """
    q = np.moveaxis(np.array(q, dtype=np.float64), axis, 0)
    dots = np.einsum("t...i,t...i->t...", q[1:], q[:-1])
    flips = np.cumsum(dots < 0, axis=0) % 2
    q[1:] *= np.where(flips == 1, -1.0, 1.0)[..., None]
    return np.moveaxis(q, 0, axis)


def quaternion_matrices(q) -> np.ndarray:
    """Rotations ``(..., 3, 3)`` of quaternions ``q (..., 4)`` as ``(x, y, z, w)``, normalised first."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], axis=-1).reshape(*q.shape[:-1], 3, 3)
