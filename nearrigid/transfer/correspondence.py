"""Triangle correspondence between a source and a target mesh (Sumner & Popović 2004, Sec. 5).

Arrays in, arrays out; caching belongs to the caller (``pipeline.transfer_job``). A correspondence
is an ``(k, 2)`` int64 array of (source_face, target_face) pairs in which every target face
appears at least once; :func:`nearrigid.transfer.transfer.transfer` sums the transfer objective over it.
"""

from __future__ import annotations

import logging

import numpy as np

from .. import validate as _validate
from ..geometry import face_normals
from ..unit_frame import unit_frame

log = logging.getLogger(__name__)

__all__ = ["identity_correspondence", "marker_correspondence", "read_markers_text"]

#: Default nricp schedule ``(wc, wi, ws, wl, wn)`` per step (trimesh's names), Sumner's Sec. 5
#: weights: a first step on the markers alone, then the closest-point weight ``wc`` growing from
#: 1 to 5000 in four steps with ``ws = 1`` and ``wi = 0.001``.
DEFAULT_STEPS = (
    (0.0, 0.001, 1.0, 1000.0, 0.0),
    (1.0, 0.001, 1.0, 1000.0, 0.0),
    (20.0, 0.001, 1.0, 1000.0, 0.0),
    (300.0, 0.001, 1.0, 1000.0, 0.0),
    (5000.0, 0.001, 1.0, 1000.0, 0.0),
)


def identity_correspondence(n_faces: int) -> np.ndarray:
    """Face ``i`` of the source corresponds to face ``i`` of the target.

    Parameters
    ----------
    n_faces : int

    Returns
    -------
    (n_faces, 2) int64
    """
    if int(n_faces) < 1:
        raise _validate.InputError(f"n_faces: expected at least 1, got {n_faces}")
    i = np.arange(int(n_faces), dtype=np.int64)
    return np.stack([i, i], axis=1)


def read_markers_text(text: str, name: str = "markers") -> np.ndarray:
    """Parse a marker file's text: a count ``N`` then ``src, tgt`` 0-based vertex pairs per line.

    Parameters
    ----------
    text : str
    name : str
        Used in error messages (the caller passes the file name).

    Returns
    -------
    (N, 2) int64
    """
    lines = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines:
        raise _validate.InputError(f"{name}: empty marker file (expected a count then 'src, tgt' pairs)")
    try:
        n = int(lines[0])
    except ValueError:
        raise _validate.InputError(f"{name}: first line must be the number of marker pairs, got {lines[0]!r}") from None
    rows = []
    for i, ln in enumerate(lines[1:], start=2):
        parts = ln.replace(",", " ").split()
        if len(parts) != 2:
            raise _validate.InputError(f"{name}: line {i}: expected 'src, tgt', got {ln!r}")
        try:
            rows.append((int(parts[0]), int(parts[1])))
        except ValueError:
            raise _validate.InputError(f"{name}: line {i}: expected two integer vertex indices, got {ln!r}") from None
    if len(rows) != n:
        raise _validate.InputError(f"{name}: header says {n} marker pairs, found {len(rows)}")
    if n == 0:
        raise _validate.InputError(f"{name}: expected at least one marker pair, got 0")
    return np.asarray(rows, dtype=np.int64)


def _centroids_normals(V, F):
    return V[F].mean(axis=1), face_normals(V, F)[0]


def _closest_compatible(query_c, query_n, ref_c, ref_n, k: int) -> np.ndarray:
    """For each query face, the nearest reference face by centroid whose normal is within 90°."""
    from scipy.spatial import cKDTree

    k = min(k, len(ref_c))
    _, idx = cKDTree(ref_c).query(query_c, k=k)
    idx = idx.reshape(len(query_c), k)
    ok = np.einsum("qkj,qj->qk", ref_n[idx], query_n) > 0.0
    # First compatible candidate, or the nearest one if none of the k are compatible.
    pick = np.where(ok.any(axis=1), ok.argmax(axis=1), 0)
    return idx[np.arange(len(idx)), pick]


def marker_correspondence(source_V, source_F, target_V, target_F, markers, *, steps=DEFAULT_STEPS,
                          candidates: int = 16, both_directions: bool = True,
                          return_deformed: bool = False):
    """Sumner's marker-driven triangle correspondence between two different meshes.

    Parameters
    ----------
    source_V : (n_s, 3) float64
        Source reference pose.
    source_F : (m_s, 3) int64
    target_V : (n_t, 3) float64
        Target reference pose.
    target_F : (m_t, 3) int64
    markers : (N, 2) int64
        (source_vertex, target_vertex) pairs, 0-based.
    steps : sequence of (wc, wi, ws, wl, wn)
        The non-rigid ICP schedule handed to ``trimesh.registration.nricp_sumner``.
    candidates : int
        Nearest centroids examined when looking for a face with a compatible normal.
    both_directions : bool
        Also pair every source face with its closest compatible target face (Sumner's set ``M``
        takes both directions); otherwise only target -> source.
    return_deformed : bool
        Also return the source reference deformed onto the target.

    Returns
    -------
    correspondence : (k, 2) int64
        Unique (source_face, target_face) pairs sorted by target face; every target face appears.
    deformed : (n_s, 3) float64
        Only with ``return_deformed``.

    Notes
    -----
    Sumner & Popović 2004, Sec. 5: the source reference is deformed onto the target with the
    markers as constraints and smoothness/identity regularisation (trimesh's ``nricp_sumner``,
    which implements that step; its marker term is a heavily weighted soft constraint, ``wl``,
    rather than an exact one), then triangles are matched by closest centroid among those whose
    normals differ by less than 90°. Both meshes are mapped to the source's unit frame
    (:func:`nearrigid.unit_frame.unit_frame`) first, and nricp fits the markers first, so the
    source's units (1e-200 or 1e200 alike) and placement do not matter (the 1.68x larger
    horse-gallop reference gives exactly the horse-reference correspondence). Closest points are
    taken on the target's vertices (a k-d tree), so no spatial-index package is needed. Cost: a
    sparse factorisation per step over ``n_s + m_s`` unknowns: 10-20 s in all for the 16.8k-face
    horse onto the 43.8k-face camel on 2 cores.
    """
    import trimesh
    from trimesh.registration import nricp_sumner

    Vs = _validate.as_vertices(source_V, "source_V")
    Fs = _validate.as_faces(source_F, len(Vs), "source_F")
    Vt = _validate.as_vertices(target_V, "target_V")
    Ft = _validate.as_faces(target_F, len(Vt), "target_F")
    mk = _validate.as_markers(markers, len(Vs), len(Vt))

    # Both meshes in the source's unit frame: nricp normalises by the source too, but its sparse
    # system is built first and becomes singular at 1e200 units.
    frame = unit_frame(Vs)
    Vs, Vt = frame.to_unit(Vs), frame.to_unit(Vt)
    src = trimesh.Trimesh(Vs.copy(), Fs.copy(), process=False, validate=False)
    tgt = trimesh.Trimesh(Vt.copy(), Ft.copy(), process=False, validate=False)
    deformed = nricp_sumner(
        src, tgt,
        source_landmarks=mk[:, 0], target_positions=Vt[mk[:, 1]],
        steps=[list(s) for s in steps], use_faces=False,
    )
    deformed = np.ascontiguousarray(deformed, dtype=np.float64)
    miss = np.linalg.norm(deformed[mk[:, 0]] - Vt[mk[:, 1]], axis=1)
    log.info("marker_correspondence: markers fitted to %.3g max / %.3g mean", miss.max() * frame.scale,
             miss.mean() * frame.scale)

    cs, ns = _centroids_normals(deformed, Fs)
    ct, nt = _centroids_normals(Vt, Ft)
    t2s = _closest_compatible(ct, nt, cs, ns, candidates)
    pairs = [np.stack([t2s, np.arange(len(Ft))], axis=1)]
    if both_directions:
        s2t = _closest_compatible(cs, ns, ct, nt, candidates)
        pairs.append(np.stack([np.arange(len(Fs)), s2t], axis=1))
    C = np.unique(np.concatenate(pairs).astype(np.int64), axis=0)
    C = C[np.lexsort((C[:, 0], C[:, 1]))]
    if return_deformed:
        return C, frame.from_unit(deformed)
    return C
