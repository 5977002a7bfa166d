"""Per-face deformation gradients with Sumner's fourth vertex (Lee et al. 2006, Eq. 1-3).

Streaming-friendly: :func:`reference_frames_inverse` is computed once on the reference pose and
:func:`frame_gradients` turns one deformed frame into ``(m, 3, 3)`` gradients, so callers that only
need a per-frame reduction never hold ``(T, m, 3, 3)`` in memory.
"""

from __future__ import annotations

import numpy as np

from .. import validate as _validate
from ..constants import DEGENERATE_AREA_RTOL


#: Faces per block in :func:`reference_frames_inverse` (memory only; the values do not depend on it).
_INVERSE_BLOCK = 65536


def _sumner_frames(V: np.ndarray, F: np.ndarray):
    """Edge matrices ``[v2-v1, v3-v1, v4-v1]`` as columns, ``(m, 3, 3)``, and the doubled areas."""
    v1 = V[F[:, 0]]
    e1 = V[F[:, 1]] - v1
    e2 = V[F[:, 2]] - v1
    n = np.cross(e1, e2)
    n_len = np.linalg.norm(n, axis=1)
    # Eq. 1 divides the normal by the square root of its length, so |v4 - v1| = sqrt(2 area) has
    # the units of an edge length and the frame scales uniformly with the mesh.
    scale = 1.0 / np.sqrt(np.maximum(n_len, np.finfo(np.float64).tiny))
    e3 = n * scale[:, None]
    return np.stack([e1, e2, e3], axis=2), n_len


def _double_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """``|(v2 - v1) x (v3 - v1)|`` per face, the values of :func:`_sumner_frames` bit for bit.

    On coordinate rows ``(3, m)`` with the products and sums in ``np.cross`` / ``np.linalg.norm``'s
    order, without the ``(m, 3, 3)`` frames: a quarter of the time on 1M faces.
    """
    Vt = np.ascontiguousarray(V.T)
    x1 = Vt[:, F[:, 0]]
    e1 = Vt[:, F[:, 1]] - x1
    e2 = np.subtract(Vt[:, F[:, 2]], x1, out=x1)
    sq = np.empty(len(F))
    tmp = np.empty(len(F))
    for r, (p, q) in enumerate(((1, 2), (2, 0), (0, 1))):  # n_r of n = e1 x e2, then its square
        n_r = np.multiply(e1[p], e2[q])
        n_r -= np.multiply(e1[q], e2[p], out=tmp)
        n_r *= n_r
        if r == 0:
            sq[:] = n_r
        else:
            sq += n_r
    return np.sqrt(sq, out=sq)


def degenerate_faces(V, F) -> np.ndarray:
    """Faces whose area is at or below ``DEGENERATE_AREA_RTOL`` times the mean face area.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64

    Returns
    -------
    (m,) bool
    """
    double_area = _double_areas(np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64))
    mean = double_area.mean()
    if mean <= 0:
        return np.ones(len(F), dtype=bool)
    return double_area <= DEGENERATE_AREA_RTOL * mean


def reference_frames_inverse(V, F) -> tuple[np.ndarray, np.ndarray]:
    """Inverse Sumner frames of the reference pose, ``V^{-1}`` of Eq. 2.

    Parameters
    ----------
    V : (n, 3) float64
        Reference-pose vertex positions.
    F : (m, 3) int64

    Returns
    -------
    Vinv : (m, 3, 3) float64
        ``inv([v2-v1, v3-v1, v4-v1])`` per face; for degenerate faces the pseudo-inverse, so
        every entry is finite.
    degenerate : (m,) bool
        Faces whose frame was near-singular (see :func:`degenerate_faces`); their gradients are
        not meaningful and callers should replace them (``segment`` takes neighbours' values).
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    # In blocks of faces, the inverses in place: every frame is formed and inverted on its own, so
    # the values are those of one pass, with O(block) temporaries instead of five (m, 3) arrays
    # and a second (m, 3, 3) one (200 MB on a 1M-face mesh).
    blocks = [(a, min(a + _INVERSE_BLOCK, len(F))) for a in range(0, len(F), _INVERSE_BLOCK)]
    E, double_area = np.empty((len(F), 3, 3)), np.empty(len(F))
    for a, b in blocks:
        E[a:b], double_area[a:b] = _sumner_frames(V, F[a:b])
    mean = double_area.mean()
    degenerate = double_area <= DEGENERATE_AREA_RTOL * max(mean, np.finfo(np.float64).tiny)
    if not degenerate.any():
        for a, b in blocks:
            E[a:b] = np.linalg.inv(E[a:b])
        return E, degenerate
    Vinv = np.empty_like(E)
    good = ~degenerate
    if good.any():
        Vinv[good] = np.linalg.inv(E[good])
    if degenerate.any():
        Vinv[degenerate] = np.linalg.pinv(E[degenerate])
    return Vinv, degenerate


def frame_gradients(Vinv: np.ndarray, X, F) -> np.ndarray:
    """Deformation gradients ``M = Ṽ V^{-1}`` (Eq. 3) of one deformed frame.

    Parameters
    ----------
    Vinv : (m, 3, 3) float64
        From :func:`reference_frames_inverse`.
    X : (n, 3) float64
        Deformed vertex positions of one frame.
    F : (m, 3) int64

    Returns
    -------
    M : (m, 3, 3) float64
    """
    F = np.asarray(F, dtype=np.int64)
    m = len(F)
    out = np.empty((m, 3, 3))
    kernel = GradientKernel(Vinv, F, m)
    kernel(np.ascontiguousarray(np.asarray(X, dtype=np.float64).T), 0, m, out.reshape(m, 9))
    return out


class GradientKernel:
    """Eq. 1-3 for a block of faces from component arrays: every operation on contiguous ``(k,)`` rows.

    ``kernel(Xt, a, b, out)`` writes the gradients of faces ``a:b`` into ``out (b - a, 9)``
    (row-major 3x3) from the frame's ``Xt (3, n)`` (coordinates as rows). The Sumner frame is
    never stacked into ``(k, 3, 3)`` matrices and the product ``Ṽ V^{-1}`` is written out as
    ``M[r, j] = e1_r V^{-1}[0, j] + e2_r V^{-1}[1, j] + e3_r V^{-1}[2, j]``: on a 1.08M-face mesh
    a quarter of the time of ``np.matmul`` over the stack (one BLAS call per 3x3 product) plus
    the stacking. Every face is computed on its own, so blocks give the values of one call.
    Buffers for ``chunk`` faces are reused.
    """

    def __init__(self, Vinv, F, chunk: int):
        m = len(F)
        self.corners = np.ascontiguousarray(np.asarray(F, dtype=np.int64).T)  # (3, m)
        self.Vt = np.ascontiguousarray(np.asarray(Vinv, dtype=np.float64).reshape(m, 9).T)  # (9, m): V^{-1}[c, j] at 3c + j
        self.size = max(1, min(int(chunk), m))
        self._allocate()

    def _allocate(self) -> None:
        k = self.size
        self.x = np.empty((3, 3, k))  # corner, coordinate, face
        self.e = np.empty((3, 3, k))  # e1, e2, e3 (the scaled normal)
        self.M = np.empty((9, k))
        self.tmp = np.empty((3, k))
        self.len = np.empty(k)

    def buffers(self) -> "GradientKernel":
        """A copy sharing the reference frames, with its own buffers (for another thread)."""
        import copy

        other = copy.copy(self)
        other._allocate()
        return other

    def __call__(self, Xt, a: int, b: int, out) -> None:
        k = b - a
        x, e, M, tmp, ln = self.x[:, :, :k], self.e[:, :, :k], self.M[:, :k], self.tmp[:, :k], self.len[:k]
        for c in range(3):  # mode="clip": corners are vertices of the mesh; "raise" buffers a take with out=
            np.take(Xt, self.corners[c, a:b], axis=1, out=x[c], mode="clip")
        np.subtract(x[1], x[0], out=e[0])
        np.subtract(x[2], x[0], out=e[1])
        e1, e2, n = e[0], e[1], e[2]
        for r, (p, q) in enumerate(((1, 2), (2, 0), (0, 1))):  # n = e1 x e2
            np.multiply(e1[p], e2[q], out=n[r])
            np.multiply(e1[q], e2[p], out=tmp[0])
            n[r] -= tmp[0]
        # Eq. 1: v4 - v1 = n / sqrt(|n|), so |v4 - v1| = sqrt(2 area) scales like an edge.
        np.multiply(n, n, out=tmp)
        np.add(tmp[0], tmp[1], out=ln)
        ln += tmp[2]
        np.sqrt(ln, out=ln)
        np.maximum(ln, np.finfo(np.float64).tiny, out=ln)
        np.sqrt(ln, out=ln)
        np.divide(1.0, ln, out=ln)
        n *= ln
        V = self.Vt[:, a:b]
        for r in range(3):
            row = M[3 * r:3 * r + 3]
            np.multiply(V[0:3], e[0, r], out=row)
            for c in (1, 2):
                np.multiply(V[3 * c:3 * c + 3], e[c, r], out=tmp)
                row += tmp
        out[...] = M.T


def deformation_gradients(frames, faces) -> np.ndarray:
    """Deformation gradient of every face in every frame relative to ``frames[0]``.

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose.
    faces : (m, 3) int64

    Returns
    -------
    M : (T, m, 3, 3) float64
        ``M[t, i]`` maps the reference Sumner frame of face ``i`` onto its frame at time ``t``
        (``M[0]`` is the identity up to round-off). For a face mapped by an affine map
        ``x -> A x + b``, ``M`` acts as ``A`` on the triangle's plane exactly; the normal column
        matches ``A`` when ``A`` is a rotation times a uniform scale ``s`` with the fourth vertex
        following as ``s`` (the normal is scaled by ``sqrt(|n|)``, which grows as ``s``).

    Notes
    -----
    Lee, Wang & Chen 2006, Eq. 1-3, after Sumner & Popović 2004: the fourth vertex
    ``v4 = v1 + (v2-v1)x(v3-v1) / sqrt(|(v2-v1)x(v3-v1)|)`` makes the 3x3 frame invertible.
    This helper holds all frames at once; streaming callers use :func:`frame_gradients`.
    """
    X = _validate.as_frames(frames, min_frames=1)
    F = _validate.as_faces(faces, X.shape[1])
    Vinv, _ = reference_frames_inverse(X[0], F)
    return np.stack([frame_gradients(Vinv, X[t], F) for t in range(X.shape[0])])
