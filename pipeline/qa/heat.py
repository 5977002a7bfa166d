"""The per-face deformation a heat map shows: each face's largest ``D_ij`` to a neighbour (Fig. 2a)."""

from __future__ import annotations

import numpy as np

from nearrigid.validate import as_faces, as_frames
from nearrigid.paper.dual_graph import DualGraph, deformation_distance, dual_graph
from nearrigid.geometry import face_max  # noqa: F401  (re-exported: the heat map's per-face maximum)
from nearrigid.unit_frame import unit_frame


def face_heat(frames, faces, graph: DualGraph | None = None) -> np.ndarray:
    """Each face's largest deformation distance to a neighbour (the paper's Fig. 2a).

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the reference pose.
    faces : (m, 3) int64
    graph : DualGraph, optional
        ``dual_graph(frames[0], faces)``, built if not given.

    Returns
    -------
    (m,) float64
        ``max_j D_ij`` (Eq. 4) over the neighbours ``j`` of face ``i``, in inverse units of the
        graph's lengths (of ``frames`` when the graph is built here); zeros for a single frame.

    Notes
    -----
    The gradients are computed in the unit frame of ``frames[0]`` (their cross products
    overflow at 1e154 units); ``D_ij``'s length is ``graph.geod``.
    """
    X = as_frames(frames, min_frames=1)
    F = as_faces(faces, X.shape[1])
    frame = unit_frame(X[0])
    X = frame.to_unit(X)
    length = 1.0
    if graph is None:
        graph, length = dual_graph(X[0], F), frame.scale
    if len(X) < 2:
        return np.zeros(len(F))
    return face_max(graph.pairs, deformation_distance(X, F, graph), len(F)) / length
