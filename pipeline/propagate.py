"""Carry per-face data from the coarse mesh back to the fine mesh by nearest coarse face.

The segmentation runs on the simplified mesh (``pipeline.coarse``); every fine face then takes the
label of the coarse face closest to it in the reference pose, and the fine boundary refinement
(``nearrigid.boundary``) redraws the cuts on the fine mesh.
"""

from __future__ import annotations

import logging

import numpy as np

from nearrigid import _validate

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
    Queries Open3D's ``RaycastingScene.compute_closest_points`` (an Embree BVH) at fine face
    centroids. Open3D works in float32: both meshes are shifted by the coarse bounding-box centre
    before the conversion, so precision depends on the mesh size, not on its distance from the
    origin; faces closer than ~1e-7 of the mesh size are ties broken by Embree.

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
    if len(Fc) >= np.iinfo(np.uint32).max:
        raise _validate.InputError(f"F_coarse: expected fewer than 2^32 - 1 faces, got {len(Fc)}")

    import open3d as o3d

    centre = 0.5 * (Vc.min(axis=0) + Vc.max(axis=0))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(Vc - centre, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(Fc, dtype=np.uint32)),
    )
    centroids = Vf[Ff].mean(axis=1) - centre
    result = scene.compute_closest_points(o3d.core.Tensor(np.ascontiguousarray(centroids, dtype=np.float32)))
    nearest = result["primitive_ids"].numpy().astype(np.int64)
    bad = nearest >= len(Fc)
    if bad.any():
        # Open3D reports "nothing found" as an invalid id (2^32 - 1); never seen, but never let it index.
        raise _validate.InputError(
            f"F_coarse: no coarse face found for {int(bad.sum())} of {len(Ff)} fine faces "
            "(is the coarse mesh empty or not finite?)"
        )
    return nearest


def propagate_labels(V_fine, F_fine, V_coarse, F_coarse, coarse_labels) -> np.ndarray:
    """Label every fine face with the label of its nearest coarse face.

    Parameters
    ----------
    V_fine : (n, 3) float64
    F_fine : (m, 3) int64
    V_coarse : (nc, 3) float64
    F_coarse : (mc, 3) int64
    coarse_labels : (mc,) int64
        Part label per coarse face.

    Returns
    -------
    labels : (m,) int64
        Fine labels, with the coarse label values kept as they are (not renumbered): a coarse
        part that no fine face is nearest to is absent, which is logged.

    Notes
    -----
    See :func:`nearest_faces` for the query and its float32 precision.
    """
    nearest = nearest_faces(V_fine, F_fine, V_coarse, F_coarse)
    n_coarse = len(np.asarray(F_coarse))
    labels = np.asarray(coarse_labels)
    if labels.shape != (n_coarse,):
        raise _validate.InputError(f"coarse_labels: expected shape ({n_coarse},), got {labels.shape}")
    if not np.issubdtype(labels.dtype, np.integer):
        if np.issubdtype(labels.dtype, np.floating) and np.all(np.isfinite(labels)) and np.all(labels == np.round(labels)):
            labels = labels.astype(np.int64)
        else:
            raise _validate.InputError(f"coarse_labels: expected integer part labels, got dtype {labels.dtype}")
    fine = labels.astype(np.int64)[nearest]
    lost = np.setdiff1d(labels, fine)
    if lost.size:
        log.warning("%d coarse part(s) reach no fine face and vanish: %s", lost.size, lost[:10].tolist())
    return fine
