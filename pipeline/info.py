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
    return int(np.count_nonzero(np.bincount(label[members])))


def _diagonal(lo, hi) -> float:
    """Length of the box diagonal without overflow (``math.hypot`` rescales; halves never overflow)."""
    return 2.0 * math.hypot(*(0.5 * np.asarray(hi, dtype=np.float64) - 0.5 * np.asarray(lo, dtype=np.float64)))


def _edges(F: np.ndarray, n: int) -> dict:
    """Edge counts and components of ``F``: one sort of the corners' edge keys.

    The three edges of face ``f`` are corners ``3f .. 3f + 2`` (``(v0, v1), (v1, v2), (v2, v0)``),
    keyed ``min * n + max``; in sorted order an edge's corners are consecutive, so two
    neighbours with one key are two faces sharing that edge (the face graph of
    ``edge_components``), and the distinct keys are the vertex graph of ``components``.
    """
    a, b = F.reshape(-1), F[:, [1, 2, 0]].reshape(-1)
    key = np.minimum(a, b) * np.int64(n) + np.maximum(a, b)
    order = np.argsort(key)
    key = key[order]
    first = np.ones(key.size, dtype=bool)
    np.not_equal(key[1:], key[:-1], out=first[1:])
    starts = np.flatnonzero(first)
    per_edge = np.diff(np.append(starts, key.size))
    shared = np.flatnonzero(~first[1:])
    edge = key[starts]
    return {
        "edges": int(starts.size),
        "components": _component_count(n, edge // n, edge % n, F[:, 0]),
        "edge_components": _component_count(len(F), order[shared] // 3, order[shared + 1] // 3, np.arange(len(F))),
        "boundary_edges": int(np.count_nonzero(per_edge == 1)),
        "non_manifold_edges": int(np.count_nonzero(per_edge >= 3)),
    }


def _duplicate_faces(F: np.ndarray, n: int) -> int:
    """Faces on the same vertex set as an earlier face: one sort of one int64 key per face when n^3 fits."""
    lo = np.minimum(np.minimum(F[:, 0], F[:, 1]), F[:, 2])
    hi = np.maximum(np.maximum(F[:, 0], F[:, 1]), F[:, 2])
    mid = F[:, 0] + F[:, 1] + F[:, 2] - lo - hi
    if n ** 3 < 2 ** 63:
        key = np.sort((lo * np.int64(n) + mid) * np.int64(n) + hi)
        return int(np.count_nonzero(key[1:] == key[:-1]))
    rows = np.stack([lo, mid, hi], axis=1)[np.lexsort((hi, mid, lo))]
    return int(np.count_nonzero(np.all(rows[1:] == rows[:-1], axis=1)))


def _extremes(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-coordinate min and max of ``A (N, 3)`` (C-contiguous) in contiguous passes.

    Reducing ``(N, 3)`` over its first axis runs an inner loop of length 3; as ``(N / L, 3L)``
    the reduction runs along rows of ``3L`` (~10x faster on 1M faces x 49 frames), then ``L``.
    """
    L = 1024
    q = (len(A) // L) * L
    head, tail = A[:q].reshape(-1, 3 * L), A[q:]
    parts_lo = [tail.min(axis=0)] if len(tail) else []
    parts_hi = [tail.max(axis=0)] if len(tail) else []
    if q:
        parts_lo.append(head.min(axis=0).reshape(L, 3).min(axis=0))
        parts_hi.append(head.max(axis=0).reshape(L, 3).max(axis=0))
    return np.min(parts_lo, axis=0), np.max(parts_hi, axis=0)


def _frame_pass(X, frame, U0, source) -> tuple[float, np.ndarray, np.ndarray]:
    """One pass over the frames: the largest ``|x_t - x_0|`` in the unit frame, and the bounding box of all frames.

    ``frame.to_unit(x_t) - U0`` by the same operations (subtract the centre, divide by the scale,
    subtract ``U0``) into one reused buffer; squared lengths summed per column in the order of a
    sum over the last axis (the same values). A frame beyond float64 in the unit frame is refused
    as :func:`pipeline.units.to_unit` refuses it.
    """
    lo, hi = _extremes(X[0])
    best = 0.0
    d = np.empty_like(U0)
    sq = np.empty(len(U0))
    for t in range(1, X.shape[0]):
        t_lo, t_hi = _extremes(X[t])
        lo, hi = np.minimum(lo, t_lo), np.maximum(hi, t_hi)
        if frame.is_identity:
            np.copyto(d, X[t])
        else:
            with np.errstate(over="ignore", invalid="ignore"):
                np.subtract(X[t], frame.center, out=d)
                d /= frame.scale
        with np.errstate(over="ignore", invalid="ignore"):
            d -= U0
            np.multiply(d, d, out=d)
            np.add(d[:, 0], d[:, 1], out=sq)
            sq += d[:, 2]
            best = max(best, float(sq.max()))
        if not np.isfinite(best):
            to_unit(X[t], frame, source)  # raises InputError naming source
    return math.sqrt(best), lo, hi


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
    Edges are undirected vertex pairs found with one sort of the corners' edge keys; components
    come from :func:`scipy.sparse.csgraph.connected_components` on the graph of the distinct
    edges (``components``) and on the faces joined through shared edges (``edge_components``).
    The frames are read once, one at a time. Nothing loops over faces.
    """
    X, F = anim.frames, anim.faces
    T, n, _ = X.shape
    m = F.shape[0]
    V0 = X[0]
    edges = _edges(F, n)
    lo, hi = V0.min(axis=0), V0.max(axis=0)
    diag = _diagonal(lo, hi)
    # Displacements and degeneracy in the reference's unit frame: squared lengths of 1e200-unit
    # meshes overflow, of 1e-200-unit meshes underflow.
    frame = unit_frame(V0)
    U0 = frame.to_unit(V0)
    disp, lo_all, hi_all = _frame_pass(X, frame, U0, anim.source)
    diag_unit = _diagonal(U0.min(axis=0), U0.max(axis=0))
    return {
        "frames": int(T),
        "vertices": int(n),
        "faces": int(m),
        "edges": edges["edges"],
        "components": edges["components"],
        "edge_components": edges["edge_components"],
        "boundary_edges": edges["boundary_edges"],
        "non_manifold_edges": edges["non_manifold_edges"],
        "unreferenced_vertices": int(n - np.count_nonzero(np.bincount(F.ravel(), minlength=n))),
        "duplicate_faces": _duplicate_faces(F, n),
        "degenerate_faces": int(np.count_nonzero(nearrigid.degenerate_faces(U0, F))),
        "watertight": edges["boundary_edges"] == 0 and edges["non_manifold_edges"] == 0,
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
