"""The original mesh's rigidity error of coarse labellings, refitting only the parts that changed.

The fixed-K swap (``--parts K``, :func:`nearrigid.part_swap`) keeps a move only if the original
mesh's error of its labels does not rise. Each trial changes a few parts (one split, one merge,
their neighbours settled by a short refinement); the others keep exactly their vertices, so
their best rigid motions and residuals are the same as before. Fitting every part of a
million-face mesh in every frame for every trial is what made the search cost as much as the
rest of the run.
"""

from __future__ import annotations

import hashlib

import numpy as np

import nearrigid
from nearrigid import _validate
from nearrigid.rigidity import fit_weighted_rigid_motions


class FineScore:
    """``score(coarse_labels) -> float``: :func:`nearrigid.rigidity_error` of the labels carried to the original mesh.

    Parameters
    ----------
    frames : (T, n, 3) float64
        The original animation, in the pipeline's unit frame (:func:`pipeline.units.unit_animation`).
    faces : (m, 3) int64
    fine_graph : DualGraph
        Dual graph of the original mesh.
    coarse_of_face : (m,) int64
        Coarse face of every original face.

    Notes
    -----
    A call carries the coarse labels to the original faces, makes every part one connected
    patch (:func:`nearrigid.merge_islands`), numbers them in order of first appearance and puts
    every vertex in the part holding most of its incident area (:func:`nearrigid.vertex_labels`),
    as the report's error does. A part's summed squared residual under its best rigid motions
    depends on its set of vertices only, so it is remembered by that set (a digest of the sorted
    vertex ids) and only parts not seen before are fitted, all in one
    :func:`nearrigid.rigidity.fit_weighted_rigid_motions` call on their vertices (the residual
    from the fit's moments, no per-vertex pass). The error is then
    ``1000 sqrt(sum_k sq_k / (3 n T)) / d`` (Kavan et al. 2010, as the report's): equal to
    :func:`nearrigid.rigidity_error` up to round-off (relative ``1e-9`` at most on the test
    animations), and the same labels always give the same value.
    """

    def __init__(self, frames, faces, fine_graph, coarse_of_face):
        self.X = np.asarray(frames, dtype=np.float64)
        self.F = np.asarray(faces, dtype=np.int64)
        self.graph = fine_graph
        self.coarse_of_face = np.asarray(coarse_of_face, dtype=np.int64)
        V0 = self.X[0]
        self.diag = float(np.linalg.norm(V0.max(axis=0) - V0.min(axis=0))) or 1.0
        self._part_sq: dict[bytes, float] = {}
        self._scores: dict[bytes, float] = {}
        self.fitted_vertices = 0  # vertices fitted so far (what the cache saves shows here)

    def fine_labels(self, coarse_labels) -> np.ndarray:
        """``(m,)`` int64: the coarse labels on the original faces, connected, numbered ``0..K-1``."""
        carried = np.asarray(coarse_labels, dtype=np.int64)[self.coarse_of_face]
        return _validate.compact_labels(nearrigid.merge_islands(self.graph, carried))

    def __call__(self, coarse_labels) -> float:
        coarse_labels = np.ascontiguousarray(coarse_labels, dtype=np.int64)
        key = coarse_labels.tobytes()
        if key not in self._scores:
            self._scores[key] = self._score(self.fine_labels(coarse_labels))
        return self._scores[key]

    def _score(self, labels) -> float:
        vp = nearrigid.vertex_labels(self.X[0], self.F, labels)
        K = int(labels.max()) + 1
        use = np.flatnonzero(vp >= 0)
        order = use[np.argsort(vp[use], kind="stable")]  # ascending vertex ids within each part
        bounds = np.searchsorted(vp[order], np.arange(K + 1))
        keys = [hashlib.blake2b(order[bounds[k]:bounds[k + 1]].tobytes(), digest_size=16).digest() for k in range(K)]
        new = [k for k in range(K) if keys[k] not in self._part_sq and bounds[k + 1] > bounds[k]]
        if new:
            members = [order[bounds[k]:bounds[k + 1]] for k in new]
            part = np.repeat(np.arange(len(new)), [len(v) for v in members])
            vertex = np.concatenate(members)
            _, _, sq = fit_weighted_rigid_motions(self.X, part, vertex, np.ones(len(vertex)), len(new), residuals=True)
            self.fitted_vertices += len(vertex)
            for k, s in zip(new, sq):
                self._part_sq[keys[k]] = float(s)
        total = sum(self._part_sq[keys[k]] for k in range(K) if bounds[k + 1] > bounds[k])
        return 1000.0 * float(np.sqrt(total / (3 * len(use) * self.X.shape[0]))) / self.diag
