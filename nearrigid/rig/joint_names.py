"""``joint_names()``: names a rigger and a mirror tool read, from the pose's bilateral symmetry.

Blender's convention: parts of mirrored chains end in ``.L`` / ``.R`` and share a stem and a
position along the chain (``leg_front.L.2``); parts on the mirror plane are named along the body
(``spine_front.1``), the root ``root``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..constants import MIRROR_MATCHED, MIRROR_TOLERANCE, MIRROR_VERTICES

#: Share of a part's vertices on one side of the mirror plane that puts it on that side.
SIDE_SHARE = 0.8


@dataclass(frozen=True)
class MirrorPlane:
    """``(x - point) . normal = 0``; ``matched`` is the share of vertices whose mirror image lies
    within :data:`nearrigid.constants.MIRROR_TOLERANCE` of the bounding-box diagonal of a vertex."""

    point: np.ndarray
    normal: np.ndarray
    matched: float


def mirror_plane(V) -> MirrorPlane | None:
    """The bilateral symmetry plane of a pose ``V (n, 3)``, or None when it has none.

    Candidates are the planes through the centroid across each principal axis; the best is
    refined by pairing every vertex with the nearest vertex to its mirror image (a few rounds:
    the normal is the mean pair direction, the point their mean midpoint) and kept when at
    least :data:`nearrigid.constants.MIRROR_MATCHED` of the vertices have a partner within the
    tolerance. The normal's largest component is positive, so reruns agree on which side is ``.L``.
    Above :data:`nearrigid.constants.MIRROR_VERTICES` vertices a fixed sample of them is mirrored
    (the tree still holds every vertex).
    """
    from scipy.spatial import cKDTree

    V = np.asarray(V, dtype=np.float64)
    diag = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0))) or 1.0
    tree = cKDTree(V)
    c = V.mean(axis=0)
    _, axes = np.linalg.eigh((V - c).T @ (V - c))
    if len(V) > MIRROR_VERTICES:  # a wrong plane's images lie off the surface: slow queries
        V = V[np.sort(np.random.default_rng(0).choice(len(V), MIRROR_VERTICES, replace=False))]

    def reflect(point, normal):
        return V - 2.0 * ((V - point) @ normal)[:, None] * normal

    def score(point, normal, bound=np.inf):
        return np.median(tree.query(reflect(point, normal), distance_upper_bound=bound)[0])

    # Far images pruned (the symmetry plane's median is near 0); all three far: measured in full.
    scores = [score(c, axes[:, i], 0.1 * diag) for i in range(3)]
    if not np.isfinite(min(scores)):
        scores = [score(c, axes[:, i]) for i in range(3)]
    normal = axes[:, int(np.argmin(scores))]
    point = c
    for _ in range(3):  # refinement rounds
        partner = tree.query(reflect(point, normal))[1]
        d = V - tree.data[partner]
        d[d @ normal < 0] *= -1
        if np.linalg.norm(d.sum(axis=0)) == 0:
            break
        normal = d.sum(axis=0) / np.linalg.norm(d.sum(axis=0))
        point = 0.5 * (V + tree.data[partner]).mean(axis=0)
    dist = tree.query(reflect(point, normal), distance_upper_bound=2.0 * MIRROR_TOLERANCE * diag)[0]
    matched = float(np.mean(dist <= MIRROR_TOLERANCE * diag))
    if matched < MIRROR_MATCHED:
        return None
    normal = normal if normal[np.argmax(np.abs(normal))] > 0 else -normal
    return MirrorPlane(point=point, normal=normal, matched=matched)


def _sides(V, vp, K, plane):
    """``(K,)`` +1 (``.L``), -1 (``.R``) or 0 (on the plane): a part is on a side when at least
    :data:`SIDE_SHARE` of its vertices are (a thigh's seam may cross the plane a little)."""
    side = np.zeros(K, dtype=np.int64)
    if plane is None:
        return side
    s = (V - plane.point) @ plane.normal
    for k in range(K):  # parts (tens)
        sk = s[vp == k]
        share = float(np.mean(sk > 0)) if sk.size else 0.5
        side[k] = 1 if share >= SIDE_SHARE else -1 if share <= 1.0 - SIDE_SHARE else 0
    return side


def _chains(parents, side):
    """Heads of chains (a sided part whose parent is on the plane or of the other side), each
    with its members by depth."""
    K = len(parents)
    heads = [k for k in range(K) if side[k] != 0 and (parents[k] < 0 or side[parents[k]] != side[k])]
    out = {}
    for h in heads:
        members, frontier = [], [h]
        while frontier:  # breadth first down the chain
            members += frontier
            frontier = [c for k in frontier for c in np.flatnonzero(parents == k) if side[c] == side[h]]
        out[h] = members
    return out


def _depths(parents, members):
    d = {}
    for k in members:
        p, n = k, 0
        while p >= 0 and p in members and p != members[0]:
            p, n = parents[p], n + 1
        d[k] = n + 1
    return d


def joint_names(V, vertex_part, parents, joints) -> tuple:
    """Names of the joints of a part skeleton, ``.L`` / ``.R`` on mirrored chains.

    Parameters
    ----------
    V : (n, 3) float64
        The reference pose.
    vertex_part : (n,) int64
    parents : (K,) int64
    joints : (K, 3) float64
        Joint positions in the reference pose.

    Returns
    -------
    tuple of str
        Unique. Without a mirror plane (or a chain without a mirrored partner) every part is
    named along the body: ``root``, ``spine_front.1`` ...

    Notes
    -----
    The body's long axis is the principal axis of the pose within the mirror plane (the largest
    axis without one), its front the side holding more of the parts on the plane beyond the
    root. A chain on one side is paired with the chain on the other whose head joint lies
    nearest to its mirror image; the pairs are ordered along the long axis, front to back, and
    named ``leg`` (one pair), ``leg_front`` / ``leg_back`` (two) or ``leg_1`` ... (more).
    Deterministic: the same pose and parts give the same names.
    """
    V = np.asarray(V, dtype=np.float64)
    vp = np.asarray(vertex_part, dtype=np.int64)
    parents = np.asarray(parents, dtype=np.int64)
    joints = np.asarray(joints, dtype=np.float64)
    K = len(parents)
    plane = mirror_plane(V)
    side = _sides(V, vp, K, plane)
    names = [""] * K
    root = int(np.flatnonzero(parents < 0)[0])
    names[root] = "root"
    pairs, single = _pair_chains(_chains(parents, side), side, joints, plane)
    for members in single:  # a side part without a mirrored partner (a bent tail tip) is central
        side[members] = 0
    long_axis = _body_axis(V, vp, parents, side, plane)
    _name_centre(names, parents, side, joints, long_axis, root)
    for stem, members in _chain_stems(pairs, joints, long_axis):
        depth = _depths(parents, members)
        for k in members:
            names[k] = f"{stem}.{'L' if side[k] > 0 else 'R'}.{depth[k]}"
    return _unique(names)


def _body_axis(V, vp, parents, side, plane):
    c = V.mean(axis=0)
    Q = V - c
    if plane is not None:
        Q = Q - np.outer(Q @ plane.normal, plane.normal)
    _, axes = np.linalg.eigh(Q.T @ Q)
    u = axes[:, -1]
    centre = (side == 0) & (parents >= 0)
    w = np.bincount(vp[vp >= 0], minlength=len(parents)).astype(np.float64)
    lever = sum(w[k] * ((V[vp == k].mean(axis=0) - c) @ u) for k in np.flatnonzero(centre))
    return u if lever >= 0 else -u


def _name_centre(names, parents, side, joints, u, root):
    """Parts on the plane: ``spine_front.i`` / ``spine_back.i`` by their root child's side."""
    count = {}
    for child in np.flatnonzero((parents == root) & (side == 0)):
        stem = "spine_front" if (joints[child] - joints[root]) @ u >= 0 else "spine_back"
        count[stem] = count.get(stem, 0) + 1
        if count[stem] > 1:
            stem = f"{stem}{count[stem]}"
        frontier, depth = [child], 1
        while frontier:  # down the chain, branches numbered in the same depth
            for k in frontier:
                names[k] = f"{stem}.{depth}"
            frontier = [c for k in frontier for c in np.flatnonzero(parents == k) if side[c] == 0]
            depth += 1
    for k in np.flatnonzero((side == 0) & (np.array(names) == "")):
        names[k] = f"centre.{k}"  # a plane part below a sided one (rare)


def _pair_chains(chains, side, joints, plane):
    left = sorted(h for h in chains if side[h] > 0)
    right = sorted(h for h in chains if side[h] < 0)
    pairs, single = [], []
    if plane is not None and left and right:
        mirror = joints - 2.0 * ((joints - plane.point) @ plane.normal)[:, None] * plane.normal
        cost = np.linalg.norm(mirror[left][:, None] - joints[right][None], axis=2)
        from scipy.optimize import linear_sum_assignment

        rows, cols = linear_sum_assignment(cost)
        pairs = [(left[i], right[j]) for i, j in zip(rows, cols)]
    paired = {h for p in pairs for h in p}
    single = [h for h in left + right if h not in paired]
    return [(chains[a], chains[b]) for a, b in pairs], [chains[h] for h in single]


def _chain_stems(pairs, joints, u):
    """``(stem, members)`` of every mirrored chain, the pairs front to back along ``u``."""
    order = sorted(range(len(pairs)), key=lambda i: -float(joints[[pairs[i][0][0], pairs[i][1][0]]].mean(axis=0) @ u))
    if len(pairs) == 1:
        stems = ["leg"]
    elif len(pairs) == 2:
        stems = ["leg_front", "leg_back"]
    else:
        stems = [f"leg_{i + 1}" for i in range(len(pairs))]
    out = []
    for stem, i in zip(stems, order):
        out += [(stem, pairs[i][0]), (stem, pairs[i][1])]
    return out


def _unique(names) -> tuple:
    seen, out = {}, []
    for nm in names:
        seen[nm] = seen.get(nm, 0) + 1
        out.append(nm if seen[nm] == 1 else f"{nm}_{seen[nm]}")
    return tuple(out)
