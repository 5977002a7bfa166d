"""Carry per-face data from the coarse mesh back to the fine mesh by nearest coarse face.

The segmentation runs on the simplified mesh (``pipeline.coarse``); every fine face then takes the
label of the coarse face closest to it in the reference pose, and the fine boundary refinement
(``nearrigid.paper.boundary``) redraws the cuts on the fine mesh.
"""

from __future__ import annotations

import logging

import numpy as np

from nearrigid import validate as _validate

log = logging.getLogger(__name__)


def nearest_faces(V_fine, F_fine, V_coarse, F_coarse) -> np.ndarray:
    """Index of the nearest coarse face for every fine face, in the reference pose.

    Parameters
    ----------
    V_fine : (n, 3) float64
        Fine reference-pose vertices.
    F_fine : (m, 3) int64
    V_coarse : (nc, 3) float64
        Coarse reference-pose vertices (same pose and units as ``V_fine``).
    F_coarse : (mc, 3) int64

    Returns
    -------
    nearest : (m,) int64
        ``nearest[i]`` is the coarse face closest to the centroid of fine face ``i``.

    Notes
    -----
    Queries libigl's ``point_mesh_squared_distance`` (an AABB tree, float64) at fine face
    centroids. Equally distant coarse faces (a centroid on a shared coarse edge or vertex) are
    ties that libigl breaks deterministically. Until 0.1 this used Open3D's
    ``RaycastingScene.compute_closest_points``: float32, 30x slower on horse-gallop, and it chose
    a different face for 68 of 16,843 fine faces, every one of them a tie (distances equal to
    1e-17 of the diagonal); importing Open3D also cost 0.8 s of the 3 s command.

    Centroids alone were measured against the majority vote of 4 and 7 interior points per face
    on horse-gallop (16,843 fine -> 2,999 coarse faces): the chosen coarse face differs for 1.7%
    (4 points) and 5% (7 points) of fine faces, all between neighbouring coarse faces, and the
    propagated labels of a 10- or 20-part partition differ for at most 0.3% of fine faces, all on
    part boundaries that the fine refinement redraws anyway, at 3.5x the cost. Hence centroids.
    """
    Vf = _validate.as_vertices(V_fine, name="V_fine")
    Ff = _validate.as_faces(F_fine, len(Vf), name="F_fine")
    Vc = _validate.as_vertices(V_coarse, name="V_coarse")
    Fc = _validate.as_faces(F_coarse, len(Vc), name="F_coarse")
    if len(Fc) == 0:
        raise _validate.InputError("F_coarse: expected at least one coarse face, got 0")

    import igl

    # (v1 + v2 + v3) / 3 in mean's order, without the (m, 3, 3) gather and its strided reduction.
    centroids = Vf[Ff[:, 0]] + Vf[Ff[:, 1]]
    centroids += Vf[Ff[:, 2]]
    centroids /= 3.0
    _, nearest, _ = igl.point_mesh_squared_distance(centroids, Vc, Fc)
    nearest = np.asarray(nearest, dtype=np.int64).reshape(-1)
    if nearest.shape != (len(Ff),) or (len(Ff) and (nearest.min() < 0 or nearest.max() >= len(Fc))):
        raise _validate.InputError(
            f"F_coarse: no coarse face found for some of the {len(Ff)} fine faces "
            "(is the coarse mesh empty or not finite?)"
        )
    return nearest
