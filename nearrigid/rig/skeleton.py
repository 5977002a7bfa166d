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


def boundary_lengths(V, F, labels, K: int) -> np.ndarray:
    """``(K, K)`` float64: total length of the mesh edges between the faces of two parts.

    An edge with faces of parts ``a != b`` on its two sides adds its reference length to
    ``[a, b]`` and ``[b, a]``; a non-manifold edge pairs its faces in the order met.
    """
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    face = np.tile(np.arange(len(F)), 3)
    order = np.lexsort((e[:, 1], e[:, 0]))
    e, face = e[order], face[order]
    same = np.all(e[1:] == e[:-1], axis=1)
    a, b = labels[face[:-1][same]], labels[face[1:][same]]
    cross = a != b
    length = np.linalg.norm(V[e[1:][same][cross, 1]] - V[e[1:][same][cross, 0]], axis=1)
    L = np.zeros((K, K))
    np.add.at(L, (a[cross], b[cross]), length)
    return L + L.T


def _tree_centre(members, edges, area) -> int:
    """The node of a tree whose removal leaves the smallest largest piece, by area (ties: larger
    area, lower index): the body of a creature, not the end of a long limb."""
    from scipy.sparse.csgraph import breadth_first_order

    order, pred = breadth_first_order(edges, int(members[0]), directed=False)
    sub = np.asarray(area, dtype=np.float64).copy()
    for k in order[:0:-1]:  # parts (tens), leaves first
        sub[pred[k]] += sub[k]
    biggest_child = np.zeros(len(sub))
    for k in order[1:]:
        biggest_child[pred[k]] = max(biggest_child[pred[k]], sub[k])
    worst = np.full(len(sub), np.inf)
    worst[order] = np.maximum(sub[order[0]] - sub[order], biggest_child[order])
    return int(np.lexsort((np.arange(len(sub)), -np.asarray(area), worst))[0])


def part_skeleton(V, F, labels) -> Skeleton:
    """Skeleton of a segmentation: a tree along the longest part boundaries, rooted at the body.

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
    Parts are adjacent when they share a vertex. The tree is the maximum spanning tree of the
    part graph weighted by the length of the shared boundary (parts touching at vertices only
    come last), so patches of a torso chain into a spine along their long seams and a limb
    hangs from the patch it is cut from. The root is the tree's area centroid: the part whose
    removal leaves the smallest largest piece. A part graph in several pieces (separate mesh
    components) hangs the centroid of each other piece from the root, its joint at its centroid.

    Joints start where parts bend against each other: the mean reference position of the
    vertices a part shares with its parent, the centre of the ring around a limb
    (:func:`nearrigid.rig.rotation_joints.rotation_joints` moves them to the pivots). The root's
    joint is its area-weighted centroid.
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
    parents, root = _spanning_tree(adjacency, boundary_lengths(V, F, lab, K), part_area)
    Ac = A.tocsc()
    Ac.sort_indices()
    joints = centroid.copy()
    for k in np.flatnonzero(parents >= 0):  # parts (tens), never faces
        p = parents[k]
        ring = np.intersect1d(Ac.indices[Ac.indptr[k]:Ac.indptr[k + 1]],
                              Ac.indices[Ac.indptr[p]:Ac.indptr[p + 1]], assume_unique=True)
        if ring.size:
            joints[k] = V[ring].mean(axis=0)
    from .joint_tree import tree_order

    return Skeleton(parents=parents, joints=joints, order=tree_order(parents), root=root, adjacency=adjacency)


def _spanning_tree(adjacency, lengths, area):
    """Parents ``(K,)`` and root of the maximum spanning tree of the boundary lengths."""
    from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

    K = len(area)
    # Longest boundaries first: minimum spanning tree of (longest + 1 - length) on adjacent pairs.
    cost = np.where(adjacency, lengths.max() + 1.0 - lengths, 0.0)
    mst = minimum_spanning_tree(sp.csr_matrix(np.triu(cost)))
    edges = (mst + mst.T).tocsr()
    n_comp, comp = connected_components(sp.csr_matrix(adjacency), directed=False)
    centres = [_tree_centre(np.flatnonzero(comp == c), edges, area) for c in range(n_comp)]
    main = int(np.argmax(np.bincount(comp, weights=area, minlength=n_comp)))
    root = int(centres[main])
    parents = np.full(K, -1, dtype=np.int64)
    for c in range(n_comp):  # pieces of the part graph (one for a connected mesh)
        order, pred = breadth_first_order(edges, centres[c], directed=False)
        parents[order[1:]] = pred[order[1:]]
        if c != main:
            parents[centres[c]] = root
    return parents, root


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
