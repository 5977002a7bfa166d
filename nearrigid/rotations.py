"""Closest rotations and rotation averages (Moakher 2002, the paper's [24])."""

from __future__ import annotations

import numpy as np


def closest_rotation(M) -> np.ndarray:
    """Rotation nearest in Frobenius norm to each ``M`` (polar decomposition), ``(..., 3, 3)``.

    Notes
    -----
    Moakher's projected arithmetic mean of rotations is the closest rotation to their arithmetic
    mean; applied to an (area-weighted) mean of deformation gradients it gives the rotation part
    of the average deformation of a region (Lee et al. 2006, Sec. 3.2, step 3).
    """
    M = np.asarray(M, dtype=np.float64)
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d[d == 0] = 1.0
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt
