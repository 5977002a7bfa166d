"""What an animation's mesh looks like: sizes, components, boundary, non-manifold edges, bbox."""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

import nearrigid
from nearrigid.unit_frame import unit_frame

from .animation import Animation
from .units import to_unit


def _component_count(n_nodes: int, a: np.ndarray, b: np.ndarray, members: np.ndarray) -> int:
    """Connected components of the undirected graph ``(a, b)`` that contain a node of ``members``."""
    g = sp.coo_matrix((np.ones(a.size, dtype=np.int8), (a, b)), shape=(n_nodes, n_nodes)).tocsr()
    _, label = connected_components(g, directed=False)
    return int(np.unique(label[members]).size)


def _diagonal(lo, hi) -> float:
    """Length of the box diagonal without overflow (``math.hypot`` rescales; halves never overflow)."""
    return 2.0 * math.hypot(*(0.5 * np.asarray(hi, dtype=np.float64) - 0.5 * np.asarray(lo, dtype=np.float64)))


def _max_displacement(X, frame, U0, source) -> float:
    """Largest ``|x_t - x_0|`` over the frames after the first, in the unit frame.

    Squared lengths summed per column, in the order of a sum over the last axis (the same
    values), in place: a reduction over an axis of length 3 is the slow part of the pass.
    """
    best = 0.0
    for t in range(1, X.shape[0]):
        d = to_unit(X[t], frame, source)
        d -= U0
        np.multiply(d, d, out=d)
        sq = d[:, 0] + d[:, 1]
        sq += d[:, 2]
        best = max(best, float(sq.max()))
    return math.sqrt(best)


def mesh_info(anim: Animation) -> dict:
    """Summary of an animation's connectivity and extent, as plain JSON-ready values.

    Parameters
    ----------
    anim : Animation
        ``frames (T, n, 3)``, ``faces (m, 3)``.

    Returns
    -------
    dict
        ``frames``, ``vertices``, ``faces``;
        ``components``: groups of faces connected through shared vertices (two triangles that
        touch only at a corner are one component);
        ``edge_components``: groups connected through shared edges (what the dual graph of the
        segmentation sees; a corner-only contact splits);
        ``edges``, ``boundary_edges`` (edges of one face), ``non_manifold_edges`` (edges of three
        or more faces), ``unreferenced_vertices`` (in no face), ``duplicate_faces`` (same
        vertex set as an earlier face), ``degenerate_faces`` (:func:`nearrigid.degenerate_faces`
        on the reference pose), ``watertight`` (no boundary and no non-manifold edge);
        ``bbox_min``, ``bbox_max``, ``bbox_diagonal`` of the reference pose,
        ``bbox_diagonal_all_frames`` over every frame, ``max_displacement`` (largest distance
        of a vertex from its reference position over all frames, as a fraction of the
        reference bbox diagonal; 0 means nothing moves).

    Notes
    -----
    Edges are undirected vertex pairs found with one ``np.unique``; components come from
    :func:`scipy.sparse.csgraph.connected_components` on the vertex graph (``components``) and
    on the face-edge incidence graph (``edge_components``). Nothing loops over faces.
    """
    X, F = anim.frames, anim.faces
    T, n, _ = X.shape
    m = F.shape[0]
    V0 = X[0]

    corners = F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    e = np.sort(corners, axis=1)
    key = e[:, 0] * np.int64(n) + e[:, 1]
    uniq, edge_of, per_edge = np.unique(key, return_inverse=True, return_counts=True)
    edge_of = edge_of.reshape(-1)
    n_edges = int(uniq.size)

    components = _component_count(n, e[:, 0], e[:, 1], F[:, 0])
    # Faces are nodes 0..m-1 and edges nodes m..m+E-1; a face is joined to its three edges.
    face_of = np.repeat(np.arange(m, dtype=np.int64), 3)
    edge_components = _component_count(m + n_edges, face_of, m + edge_of, np.arange(m))

    tri_key = np.sort(F, axis=1)
    # Distinct vertex triples by sorting the rows (np.unique(axis=0) is ~5x slower on 1M faces).
    rows = tri_key[np.lexsort(tri_key.T[::-1])]
    duplicate = int(np.count_nonzero(np.all(rows[1:] == rows[:-1], axis=1)))

    lo, hi = V0.min(axis=0), V0.max(axis=0)
    diag = _diagonal(lo, hi)
    # One long strided pass per coordinate: reducing axes (0, 1) of (T, n, 3) runs an inner loop
    # of length 3 and is ~10x slower on 1M faces x 49 frames.
    lo_all = np.array([X[..., k].min() for k in range(3)])
    hi_all = np.array([X[..., k].max() for k in range(3)])
    # Displacements and degeneracy in the reference's unit frame: squared lengths of 1e200-unit
    # meshes overflow, of 1e-200-unit meshes underflow.
    frame = unit_frame(V0)
    U0 = frame.to_unit(V0)
    disp = _max_displacement(X, frame, U0, anim.source)
    diag_unit = _diagonal(U0.min(axis=0), U0.max(axis=0))
    n_boundary = int(np.count_nonzero(per_edge == 1))
    n_nonmanifold = int(np.count_nonzero(per_edge >= 3))
    return {
        "frames": int(T),
        "vertices": int(n),
        "faces": int(m),
        "edges": n_edges,
        "components": components,
        "edge_components": edge_components,
        "boundary_edges": n_boundary,
        "non_manifold_edges": n_nonmanifold,
        "unreferenced_vertices": int(n - np.count_nonzero(np.bincount(F.ravel(), minlength=n))),
        "duplicate_faces": duplicate,
        "degenerate_faces": int(np.count_nonzero(nearrigid.degenerate_faces(U0, F))),
        "watertight": n_boundary == 0 and n_nonmanifold == 0,
        "bbox_min": [float(v) for v in lo],
        "bbox_max": [float(v) for v in hi],
        "bbox_diagonal": diag,
        "bbox_diagonal_all_frames": _diagonal(lo_all, hi_all),
        "max_displacement": disp / diag_unit if diag_unit > 0 else 0.0,
    }


def format_mesh_info(info: dict, name: str = "") -> str:
    """A few human-readable lines for :func:`mesh_info`'s result (what ``nearrigid info`` prints)."""
    lo = ", ".join(f"{v:.4g}" for v in info["bbox_min"])
    hi = ", ".join(f"{v:.4g}" for v in info["bbox_max"])
    lines = [
        f"{name + ': ' if name else ''}{info['frames']} frames, {info['vertices']} vertices, {info['faces']} faces, "
        f"{info['edges']} edges",
        f"components: {info['components']} (shared vertices), {info['edge_components']} (shared edges)",
        f"boundary edges: {info['boundary_edges']}, non-manifold edges: {info['non_manifold_edges']}, "
        f"watertight: {'yes' if info['watertight'] else 'no'}",
        f"degenerate faces: {info['degenerate_faces']}, duplicate faces: {info['duplicate_faces']}, "
        f"unreferenced vertices: {info['unreferenced_vertices']}",
        f"bbox: [{lo}] .. [{hi}], diagonal {info['bbox_diagonal']:.4g} "
        f"(all frames {info['bbox_diagonal_all_frames']:.4g}); max displacement {info['max_displacement']:.3g} x diagonal",
    ]
    return "\n".join(lines)
