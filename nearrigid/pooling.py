"""Deformation measured on the original faces, pooled onto a coarse mesh that segments them.

Quadric simplification leaves long triangles along limbs that span joints (on a 3k-face horse,
single coarse faces reach from knee to fetlock). Such a face's own deformation gradient mixes two
bones and its Eq. 4 distances put no barrier at the joint it contains. Measured on the original
faces instead, ``D_ij`` peaks in clean rings at the joints; pooling those values and the gradients
onto the coarse faces keeps the coarse segmentation cheap and the joints where they are.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .dual_graph import DualGraph, accumulate_max_difference, dual_graph, face_gradients, finish_deformation_distance


@dataclass(frozen=True, eq=False)
class PooledDeformation:
    """Fine-mesh deformation and its coarse pooling.

    Attributes
    ----------
    fine_graph : DualGraph
    fine_D : (E_f,) float64
        Eq. 4 on the original mesh.
    coarse_gradients : (T, m_c, 3, 3) float64
        Area-weighted mean of the original faces' gradients per coarse face and frame.
    coarse_D : (E_c,) float64
        For each coarse dual edge ``(i, j)``: the largest fine ``D`` on any fine dual edge whose
        faces both map into ``{i, j}`` (inside ``i``, inside ``j`` or across them). A joint that
        lies inside a coarse face thus bars every path through that face.
    """

    fine_graph: DualGraph
    fine_D: np.ndarray
    coarse_gradients: np.ndarray
    coarse_D: np.ndarray


def pool_deformation(frames, faces, coarse_graph: DualGraph, coarse_of_face, progress=None) -> PooledDeformation:
    """One pass over the original frames: fine ``D_ij`` and the coarse pooled gradients and distances.

    Parameters
    ----------
    frames : (T, n, 3) float64, or a sequence of (n, 3) frames
        Original animation; frames are read one at a time.
    faces : (m, 3) int64
    coarse_graph : DualGraph
        Dual graph of the coarse mesh.
    coarse_of_face : (m,) int64
        Coarse face of every original face (nearest face in the reference pose).
    progress : callable, optional
        ``progress(t, T)`` per frame.

    Returns
    -------
    PooledDeformation
    """
    F = np.asarray(faces, dtype=np.int64)
    cof = np.asarray(coarse_of_face, dtype=np.int64)
    fine = dual_graph(np.asarray(frames[0], dtype=np.float64), F)
    mc = coarse_graph.n_faces
    S = sp.csr_matrix((fine.face_area, (cof, np.arange(len(F)))), shape=(mc, len(F)))
    weight = np.asarray(S.sum(axis=1)).ravel()
    weight[weight <= 0] = 1.0
    T = len(frames)
    pooled = np.empty((T, mc, 3, 3))
    D = np.zeros(fine.n_edges)
    for t, M in enumerate(face_gradients(frames, F, fine)):
        pooled[t] = (S @ M.reshape(len(F), 9)).reshape(mc, 3, 3) / weight[:, None, None]
        if t:
            accumulate_max_difference(D, M, fine.pairs)
        if progress is not None:
            progress(t + 1, T)
    fine_D = finish_deformation_distance(D, fine)

    a, b = cof[fine.pairs[:, 0]], cof[fine.pairs[:, 1]]
    inside = np.zeros(mc)
    same = a == b
    np.maximum.at(inside, a[same], fine_D[same])
    key = np.minimum(a, b).astype(np.int64) * mc + np.maximum(a, b)
    ci, cj = coarse_graph.pairs[:, 0], coarse_graph.pairs[:, 1]
    coarse_key = ci * mc + cj
    across = np.zeros(coarse_graph.n_edges)
    cross = ~same
    pos = np.searchsorted(coarse_key, key[cross])
    pos = np.clip(pos, 0, max(len(coarse_key) - 1, 0))
    hit = coarse_key[pos] == key[cross] if len(coarse_key) else np.zeros(0, bool)
    np.maximum.at(across, pos[hit], fine_D[cross][hit])
    coarse_D = np.maximum(across, np.maximum(inside[ci], inside[cj]))
    return PooledDeformation(fine_graph=fine, fine_D=fine_D, coarse_gradients=pooled, coarse_D=coarse_D)
