"""A skeleton from near-rigid parts: one joint per part, a tree over the part adjacency."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .. import validate as _validate
from ..geometry import face_areas


@dataclass(frozen=True, eq=False)
class Skeleton:
    """Joints of a part skeleton in the reference pose.

    Attributes
    ----------
    parents : (K,) int64
        Parent joint of every joint; ``-1`` for the root.
    joints : (K, 3) float64
        Joint positions in the reference pose: the centre of the boundary a part shares with its
        parent, the root's part centroid.
    order : (K,) int64
        Joints with every parent before its children (breadth first from the root).
    root : int
    adjacency : (K, K) bool
        Parts that share at least one vertex.
    """

    parents: np.ndarray
    joints: np.ndarray
    order: np.ndarray
    root: int
    adjacency: np.ndarray


def _incidence(F: np.ndarray, labels: np.ndarray, n: int, K: int) -> sp.csr_matrix:
    """``(n, K)`` 0/1: vertex ``v`` lies on a face of part ``k``."""
    A = sp.csr_matrix((np.ones(F.size), (F.ravel(), np.repeat(labels, 3))), shape=(n, K))
    A.data[:] = 1.0  # duplicates were summed
    return A


def part_skeleton(V, F, labels) -> Skeleton:
    """Skeleton of a segmentation: a tree over the part adjacency rooted at its most central part.

    Parameters
    ----------
    V : (n, 3) float64
        The reference pose.
    F : (m, 3) int64
    labels : (m,) int64
        Part ``0..K-1`` of every face, each part used; joint ``k`` is part ``k``.

    Returns
    -------
    Skeleton

    Notes
    -----
    Parts are adjacent when they share a vertex. The root is the graph centre: the part with the
    smallest eccentricity in edges, ties broken by the smallest sum of edge distances, then the
    largest area. Every other part's parent is its neighbour one edge closer to the root (ties:
    the one sharing more boundary vertices, then the lower index), so the tree follows the paths
    of a breadth-first search. A part graph in several pieces (a mesh with separate components)
    hangs the centre of each other piece from the root, with its joint at its own centroid.

    Joints sit where parts bend against each other: the mean reference position of the vertices
    a part shares with its parent, which for a limb is the centre of the ring around the joint.
    The root's joint is its area-weighted centroid. This is the skeleton extraction that Lee et
    al. (2006, Sec. 1) list among the uses of a near-rigid segmentation.
    """
    V = _validate.as_vertices(V, name="V")
    F = _validate.as_faces(F, len(V), name="F")
    lab = _validate.as_part_labels(labels, len(F))
    K = int(lab.max()) + 1
    A = _incidence(F, lab, len(V), K)
    shared = (A.T @ A).toarray()
    face_area = face_areas(V, F)
    part_area = np.bincount(lab, weights=face_area, minlength=K)
    centroid = np.stack([np.bincount(lab, weights=face_area * V[F].mean(axis=1)[:, d], minlength=K)
                         for d in range(3)], axis=1) / np.maximum(part_area, np.finfo(float).tiny)[:, None]
    adjacency = shared > 0
    np.fill_diagonal(adjacency, False)

    from scipy.sparse.csgraph import connected_components, shortest_path

    hops = shortest_path(sp.csr_matrix(adjacency.astype(np.float64)), unweighted=True, directed=False)
    n_comp, comp = connected_components(sp.csr_matrix(adjacency), directed=False)
    finite = np.where(np.isfinite(hops), hops, 0.0)
    ecc, total = finite.max(axis=1), finite.sum(axis=1)
    # lexsort: last key first; the centre of every piece of the graph.
    rank = np.empty(K, dtype=np.int64)
    rank[np.lexsort((-part_area, total, ecc))] = np.arange(K)
    centres = np.array([np.flatnonzero(comp == c)[np.argmin(rank[comp == c])] for c in range(n_comp)])
    main = int(np.argmax(np.bincount(comp, weights=part_area, minlength=n_comp)))
    root = int(centres[main])

    Ac = A.tocsc()
    Ac.sort_indices()
    parents = np.full(K, -1, dtype=np.int64)
    joints = centroid.copy()
    for c in range(n_comp):  # pieces of the part graph (one for a connected mesh)
        centre = centres[c]
        if c != main:
            parents[centre] = root
        members = np.flatnonzero((comp == c) & (np.arange(K) != centre))
        depth = hops[centre]
        for k in members:  # loop over parts (tens), never over faces
            closer = np.flatnonzero(adjacency[k] & (depth == depth[k] - 1))
            best = closer[np.lexsort((closer, -shared[k, closer]))[0]]
            parents[k] = best
            ring = np.intersect1d(Ac.indices[Ac.indptr[k]:Ac.indptr[k + 1]],
                                  Ac.indices[Ac.indptr[best]:Ac.indptr[best + 1]], assume_unique=True)
            joints[k] = V[ring].mean(axis=0)
    depth_all = np.zeros(K, dtype=np.int64)
    for k in range(K):
        p, d = parents[k], 0
        while p >= 0:
            p, d = parents[p], d + 1
        depth_all[k] = d
    order = np.lexsort((np.arange(K), depth_all)).astype(np.int64)
    return Skeleton(parents=parents, joints=joints, order=order, root=root, adjacency=adjacency)


def joint_poses(skeleton: Skeleton, R, t):
    """Local joint transforms per frame that move every part by its rigid motion.

    Parameters
    ----------
    skeleton : Skeleton
    R : (K, T, 3, 3) float64
        World motion of every part from the reference pose, ``x_t = R x_0 + t``.
    t : (K, T, 3) float64

    Returns
    -------
    rotation : (K, T, 3, 3) float64
        Each joint's rotation relative to its parent (the root's: in the world).
    translation : (K, T, 3) float64
        Each joint's origin in its parent's frame (the root's: in the world).

    Notes
    -----
    Joints are unrotated in the bind (reference) pose, at ``skeleton.joints``; their inverse
    bind matrices are then translations by ``-joints``. A joint whose world transform is
    ``G = [R | R j + t]`` moves the vertices it skins by ``G @ inverse_bind = [R | t]``, the
    part's motion; locally ``L = G_parent^-1 G``.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    g = np.einsum("ktab,kb->kta", R, skeleton.joints) + t
    rot = R.copy()
    trans = g.copy()
    child = np.flatnonzero(skeleton.parents >= 0)
    p = skeleton.parents[child]
    Rp_T = np.swapaxes(R[p], -1, -2)
    rot[child] = Rp_T @ R[child]
    trans[child] = np.einsum("ktab,ktb->kta", Rp_T, g[child] - g[p])
    return rot, trans
