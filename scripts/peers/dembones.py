"""Dem Bones (Le & Deng 2012, SSDR) through PyPI ``py-dem-bones``, as a benchmark peer.

Install with ``pip install -e '.[bench]'``. Two models:

* rigid (``max_influences=1``): every vertex follows one bone, i.e. a piecewise-rigid model with
  per-vertex parts, measured by :func:`nearrigid.piecewise_rigid_error`;
* smooth (``max_influences=4``): linear blend skinning, measured by :func:`lbs_error`.

Arrays in, arrays out, as in ``nearrigid``: ``frames (T, n, 3)`` with ``frames[0]`` the reference.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

#: The version the benchmarks were measured with (pyproject's ``bench`` extra pins it).
VERSION = "0.13.1"


class MissingPeer(RuntimeError):
    """py-dem-bones is not installed."""


@dataclass(frozen=True)
class DemBonesModel:
    """A solved skin.

    Attributes
    ----------
    rest : (n, 3) float64
        The rest pose the transforms apply to.
    weights : (n, B) float64
        Skinning weights of every vertex (rows sum to 1; one 1 per row when rigid).
    transforms : (T, B, 3, 4) float64
        ``[A | b]`` of every bone and frame, ``x_t = sum_b w_b (A x_0 + b)``.
    seconds : float
        Wall time of the solve alone.
    """

    rest: np.ndarray
    weights: np.ndarray
    transforms: np.ndarray
    seconds: float

    @property
    def vertex_bone(self) -> np.ndarray:
        """(n,) int64: the bone of largest weight of every vertex, numbered over the bones used."""
        best = np.argmax(self.weights, axis=1)
        _, compact = np.unique(best, return_inverse=True)
        return compact.astype(np.int64)

    @property
    def n_bones(self) -> int:
        """Bones that hold at least one vertex (the solver may use fewer than asked)."""
        return int(len(np.unique(np.argmax(self.weights, axis=1))))

    def positions(self) -> np.ndarray:
        """(T, n, 3) float64: the skin's reconstruction of every frame (linear blend skinning)."""
        T = self.transforms.shape[0]
        out = np.zeros((T, len(self.rest), 3))
        for b in np.flatnonzero(self.weights.any(axis=0)):  # per bone: O(T n) memory, not O(T B n)
            A, shift = self.transforms[:, b, :, :3], self.transforms[:, b, :, 3]
            out += self.weights[:, b, None] * (np.einsum("tij,vj->tvi", A, self.rest) + shift[:, None, :])
        return out


def _import():
    try:
        from py_dem_bones import solve_skinning
    except ImportError as exc:  # the caller turns this into one line for the user
        raise MissingPeer(f"py-dem-bones is not installed: pip install -e '.[bench]' "
                          f"(or pip install py-dem-bones=={VERSION})") from exc
    return solve_skinning


def solve(frames, faces, bones: int, *, max_influences: int = 1, iterations: int = 30) -> DemBonesModel:
    """Fit a Dem Bones skin with ``bones`` bones to an animation.

    Parameters
    ----------
    frames : (T, n, 3) float64
        ``frames[0]`` is the rest pose; every frame (the rest pose too) is a pose to explain.
    faces : (m, 3) int64
        Connectivity (Dem Bones' bone initialisation clusters along it).
    bones : int
        Bones asked for; the solver may use fewer (:attr:`DemBonesModel.n_bones`).
    max_influences : int
        1: rigid skin (every vertex one bone); 4: the usual smooth skin.
    iterations : int
        Dem Bones' outer iterations (its default, 30).

    Returns
    -------
    DemBonesModel
    """
    solve_skinning = _import()
    X = np.ascontiguousarray(frames, dtype=np.float64)
    F = np.ascontiguousarray(faces, dtype=np.int64)
    t0 = time.perf_counter()
    result = solve_skinning(X[0], X, int(bones), faces=F, max_influences=int(max_influences),
                            iterations=int(iterations))
    seconds = time.perf_counter() - t0
    W = np.ascontiguousarray(np.asarray(result.weights, dtype=np.float64).T)  # (n, B)
    M = np.asarray(result.transforms, dtype=np.float64)[:, :, :3, :]           # (T, B, 3, 4)
    return DemBonesModel(rest=X[0].copy(), weights=W, transforms=M, seconds=seconds)


def lbs_error(frames, model: DemBonesModel) -> float:
    """``1000 * RMS / bbox diagonal`` of the skin's own reconstruction (Kavan et al. 2010).

    For a rigid skin :func:`nearrigid.piecewise_rigid_error` of :attr:`DemBonesModel.vertex_bone`
    is the fair figure (it refits the best rigid motion of every bone, as for our parts); this
    one measures the skin as Dem Bones solved it, weights and affine transforms included.
    """
    X = np.asarray(frames, dtype=np.float64)
    d = float(np.linalg.norm(X[0].max(axis=0) - X[0].min(axis=0)))
    sq = ((model.positions() - X) ** 2).sum()
    return 1000.0 * float(np.sqrt(sq / (3 * X.shape[1] * X.shape[0]))) / d
