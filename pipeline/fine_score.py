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
import scipy.sparse as sp

import nearrigid
from nearrigid import _validate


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
    comes from its vertices' moments (:meth:`nearrigid.refine.RigidEnergy.fit_moments`: counts,
    sums and ``p q_t^T`` products per frame), and moments add: a part of this call starts from
    the moments of the previous call's parts it holds most of, and only the vertices that left
    or joined them are summed again (:meth:`~nearrigid.refine.RigidEnergy.summed_moments`, one
    pass over the frames). A trial of the swap moves a few boundaries, so that is a small share
    of the mesh. A part's residual is also remembered by its set of vertices (a digest of the
    sorted ids), so the same parts always give exactly the same value. The error is
    ``1000 sqrt(sum_k sq_k / (3 n T)) / d`` (Kavan et al. 2010, as the report's): equal to
    :func:`nearrigid.rigidity_error` up to round-off (relative ``1e-9`` at most on the test
    animations).
    """

    def __init__(self, frames, faces, fine_graph, coarse_of_face):
        from nearrigid.refine import RigidEnergy

        self.X = np.asarray(frames, dtype=np.float64)
        self.F = np.asarray(faces, dtype=np.int64)
        self.graph = fine_graph
        self.coarse_of_face = np.asarray(coarse_of_face, dtype=np.int64)
        # Only its fits from moments are used: the boundary weights (from D) play no part.
        self.energy = RigidEnergy(self.X, self.F, fine_graph, np.zeros(fine_graph.n_edges))
        V0 = self.X[0]
        self.diag = float(np.linalg.norm(V0.max(axis=0) - V0.min(axis=0))) or 1.0
        self._part_sq: dict[bytes, float] = {}
        self._scores: dict[bytes, float] = {}
        self._previous = None  # (vertex parts, their moments) of the last labelling scored
        self.summed_vertices = 0  # vertices whose moments were summed so far (what the reuse saves shows here)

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

    def _moments(self, vp, K: int) -> np.ndarray:
        """``(K, 5 + 13 T)`` moments of the parts ``vp`` (``-1``: not counted), from the previous call's where they overlap."""
        n = len(vp)
        use = vp >= 0
        if self._previous is None:
            idx = np.flatnonzero(use)
            self.summed_vertices += len(idx)
            return self.energy.summed_moments(sp.csr_matrix((np.ones(len(idx)), (vp[idx], idx)), shape=(K, n)))
        old, old_M = self._previous
        Ko = old_M.shape[0]
        both = np.flatnonzero(use & (old >= 0))
        overlap = sp.csr_matrix((np.ones(len(both)), (old[both], vp[both])), shape=(Ko, K)).toarray()
        # An old part is carried by the new part holding more than half of its vertices (at most one).
        size = np.bincount(old[old >= 0], minlength=Ko)
        owner = np.argmax(overlap, axis=1)
        owner[2 * overlap[np.arange(Ko), owner] <= size] = -1
        owner_of = np.where(old >= 0, owner[np.maximum(old, 0)], -1)
        kept = use & (owner_of == vp)
        joined = np.flatnonzero(use & ~kept)  # added to their new part
        left = np.flatnonzero((owner_of >= 0) & ~kept)  # taken out of the part that carries their old one
        carried = np.flatnonzero(owner >= 0)
        M = np.asarray(sp.csr_matrix((np.ones(len(carried)), (owner[carried], carried)), shape=(K, Ko)) @ old_M)
        if len(joined) or len(left):
            rows = np.concatenate([vp[joined], owner_of[left]])
            cols = np.concatenate([joined, left])
            signs = np.concatenate([np.ones(len(joined)), -np.ones(len(left))])
            M += self.energy.summed_moments(sp.csr_matrix((signs, (rows, cols)), shape=(K, n)))
            self.summed_vertices += len(joined) + len(left)
        return M

    def _score(self, labels) -> float:
        vp = nearrigid.vertex_labels(self.X[0], self.F, labels)
        K = int(labels.max()) + 1
        use = np.flatnonzero(vp >= 0)
        order = use[np.argsort(vp[use], kind="stable")]  # ascending vertex ids within each part
        bounds = np.searchsorted(vp[order], np.arange(K + 1))
        keys = [hashlib.blake2b(order[bounds[k]:bounds[k + 1]].tobytes(), digest_size=16).digest() for k in range(K)]
        M = self._moments(vp, K)
        self._previous = (vp, M)
        new = [k for k in range(K) if keys[k] not in self._part_sq]
        if new:
            sq = self.energy.fit_moments(M[new])[2]
            for k, s in zip(new, sq):
                self._part_sq[keys[k]] = float(s)
        total = sum(self._part_sq[keys[k]] for k in range(K))
        return 1000.0 * float(np.sqrt(total / (3 * len(use) * self.X.shape[0]))) / self.diag
