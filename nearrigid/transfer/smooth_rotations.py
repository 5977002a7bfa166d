"""Per-face rotations blended across part boundaries (the seam-free form of Lee et al. 2006, Eq. 9)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .. import validate as _validate
from ..constants import ROTATION_BLEND_STEPS
from ..geometry import face_areas
from ..rotations import closest_rotation

__all__ = ["smooth_rotations"]


def smooth_rotations(V, F, rotations, steps: int = ROTATION_BLEND_STEPS) -> np.ndarray:
    """Blend a per-face rotation field across the edges where it jumps.

    Parameters
    ----------
    V : (n, 3) float64
        The mesh the rotations live on (its face areas weight the averages).
    F : (m, 3) int64
    rotations : (m, 3, 3) float64
        One rotation per face, e.g. the per-part rotations of Eq. 9 spread to the part's faces.
    steps : int
        Rounds of face -> vertex -> face averaging: how many rings of faces on each side of a
        jump end up blended. 0 returns the input.

    Returns
    -------
    (m, 3, 3) float64
        Proper rotations. Faces more than ``steps`` rings from any jump keep their rotation
        exactly; a constant field is returned unchanged.

    Notes
    -----
    Eq. 9 turns every face of a part by that part's rotation ``P``, so each part boundary is a
    seam where neighbouring faces are asked for different rotations and the least-squares solve
    of the transfer spreads the disagreement into the smallest nearby parts. Here a vertex takes
    the area-weighted mean of its faces' rotation matrices, a face the mean of its three
    vertices', and the result is projected back onto the rotations (Moakher's projected
    arithmetic mean, :func:`nearrigid.rotations.closest_rotation`). The blend is chordal, so it
    is exact only for rotations a few tens of degrees apart, which is what neighbouring parts of
    one body have. Measured against Sumner's horse -> camel poses with each camel pose as the
    target's reference, one step lowers the mean error from 6.25 to 6.15 % of the diagonal (the
    command's 37-part segmentation; 5.03 to 5.00 % with 26 parts), and on the bent jointed tube
    of the tests the worst frame from 0.83 to 0.71 % (mean 0.59 to 0.61 %). More steps spread
    the rotations into rigid parts.
    """
    V = _validate.as_vertices(V, "V")
    F = _validate.as_faces(F, len(V), "F")
    R = np.asarray(rotations, dtype=np.float64)
    if R.shape != (len(F), 3, 3) or not np.all(np.isfinite(R)):
        raise _validate.InputError(f"rotations: expected finite ({len(F)}, 3, 3), got shape {R.shape}")
    steps = int(steps)
    if steps < 0:
        raise _validate.InputError(f"steps: expected a non-negative integer, got {steps}")
    if steps == 0:
        return R.copy()
    n, m = len(V), len(F)
    area = face_areas(V, F)
    # A mesh of zero-area faces still averages, with equal weights.
    area = np.where(area > 0, area, area.max() if area.max() > 0 else 1.0)
    faces_of = sp.csr_matrix((np.repeat(area, 3), (F.ravel(), np.repeat(np.arange(m), 3))), shape=(n, m))
    total = np.asarray(faces_of.sum(axis=1)).ravel()
    to_vertex = sp.diags(1.0 / np.where(total > 0, total, 1.0)) @ faces_of
    to_face = sp.csr_matrix((np.full(3 * m, 1.0 / 3.0), (np.repeat(np.arange(m), 3), F.ravel())), shape=(m, n))
    H = R.reshape(m, 9)
    for _ in range(steps):
        H = to_face @ (to_vertex @ H)
    H = H.reshape(m, 3, 3)
    # Far from any jump the averages reproduce the rotation to round-off: keep it bit for bit and
    # project only the blended faces (a band along the boundaries, not the whole mesh).
    out = R.copy()
    blended = np.abs(H - R).max(axis=(1, 2)) > 1e-12
    out[blended] = closest_rotation(H[blended])
    return out
