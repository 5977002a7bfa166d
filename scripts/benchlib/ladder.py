"""The resolution ladder: horse-gallop subdivided 1 -> 4 per level, cached outside the repository.

Every frame goes through one subdivision operator (same connectivity, positions a fixed linear
map of each frame's), so the animation's motion is the same at every level. The children of face
``i`` are faces ``4i .. 4i+3``; ``parent`` maps every face of a level to its face on the original
mesh. Used by ``scripts/bench`` (speed) and ``scripts/bench_quality`` (same parts at any level).
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np

#: Bump when the ladder's construction changes (old cache files are then ignored).
LADDER_VERSION = 1

SCHEMES = ("loop", "midpoint")


def subdivide_midpoint(F, n):
    """1 -> 4 split with one new vertex per edge, shared by the faces of that edge.

    Returns the sparse operator ``S (n + E, n)`` (new positions = ``S @ old``, any frame), the
    new faces ``(4m, 3)`` and the parent of every new face. Children of face ``i`` are rows
    ``4i .. 4i+3`` (corners at ``F[i, 0]``, ``F[i, 1]``, ``F[i, 2]``, then the middle one).
    """
    import scipy.sparse as sp

    m = len(F)
    corner = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    keys, inv = np.unique(corner[:, 0] * n + corner[:, 1], return_inverse=True)
    a, b = keys // n, keys % n
    E = len(keys)
    mid = n + inv.reshape(3, m).T  # midpoints of edges 01, 12, 20
    m01, m12, m20 = mid[:, 0], mid[:, 1], mid[:, 2]
    v0, v1, v2 = F[:, 0], F[:, 1], F[:, 2]
    children = np.stack([np.stack([v0, m01, m20], 1), np.stack([m01, v1, m12], 1),
                         np.stack([m20, m12, v2], 1), np.stack([m01, m12, m20], 1)], axis=1).reshape(-1, 3)
    rows = np.concatenate([np.arange(n), n + np.arange(E), n + np.arange(E)])
    cols = np.concatenate([np.arange(n), a, b])
    vals = np.concatenate([np.ones(n), np.full(2 * E, 0.5)])
    S = sp.csr_matrix((vals, (rows, cols)), shape=(n + E, n))
    return S, children.astype(np.int64), np.repeat(np.arange(m), 4)


def subdivide_loop(F, n):
    """Loop subdivision (libigl ``loop_matrix``): the same 1 -> 4 split, smooth positions."""
    import igl

    S, NF = igl.loop_matrix(np.ascontiguousarray(F, dtype=np.int64), n)
    NF = np.asarray(NF, dtype=np.int64)
    m = len(F)
    # libigl writes the four children of face i at rows 4i..4i+3; check it, the ARI needs it.
    parent = np.repeat(np.arange(m), 4)
    old = NF < n
    owner = F[parent]
    if not np.all(~old | (NF == owner[:, [0]]) | (NF == owner[:, [1]]) | (NF == owner[:, [2]])):
        raise SystemExit("igl.loop_matrix no longer puts the children of face i at rows 4i..4i+3")
    return S.tocsr(), NF, parent


def apply_all_frames(S, X):
    """``S @ X[t]`` for every frame in one sparse product."""
    T, n, _ = X.shape
    Y = S @ np.ascontiguousarray(X.transpose(1, 0, 2)).reshape(n, T * 3)
    return np.ascontiguousarray(np.asarray(Y).reshape(-1, T, 3).transpose(1, 0, 2))


def rung_paths(cache: Path, scheme: str, k: int) -> tuple[Path, Path]:
    """Cached ``.npz`` of level ``k`` and its OBJ folder."""
    stem = f"horse-gallop-{scheme}{k}-v{LADDER_VERSION}"
    return Path(cache) / f"{stem}.npz", Path(cache) / f"{stem}-obj"


def build_ladder(gallop: Path, cache: Path, scheme: str, rungs, *, obj: bool = False, rebuild: bool = False,
                 log=print) -> None:
    """Cache every level in ``rungs`` as .npz (frames, faces, frame_names, parent), OBJ folders if asked."""
    from pipeline.io.readers import read_animation
    from pipeline.io.writers import write_animation

    if scheme not in SCHEMES:
        raise ValueError(f"scheme: expected one of {SCHEMES}, got {scheme!r}")
    rungs = sorted(set(int(k) for k in rungs))
    need = [k for k in rungs if rebuild or not rung_paths(cache, scheme, k)[0].exists()]
    need_obj = [k for k in rungs if k > 0 and obj
                and (rebuild or not (rung_paths(cache, scheme, k)[1] / ".complete").exists())]
    if not need and not need_obj:
        return
    t0 = time.perf_counter()
    anim = read_animation(gallop)
    X, F, parent = anim.frames, anim.faces, np.arange(anim.n_faces)
    names = anim.frame_names
    subdivide = subdivide_loop if scheme == "loop" else subdivide_midpoint
    for k in range(max(rungs) + 1):
        npz, folder = rung_paths(cache, scheme, k)
        if k in need:
            tmp = npz.with_name(npz.stem + f".tmp-{os.getpid()}.npz")
            np.savez(tmp, frames=X, faces=F, frame_names=np.array(names, dtype=str), parent=parent)
            os.replace(tmp, npz)
            log(f"cached {scheme} rung {k}: {len(F):,} faces, {X.shape[1]:,} vertices, {X.shape[0]} frames -> {npz} "
                f"({npz.stat().st_size / 1e6:.0f} MB)")
        if k in need_obj:
            shutil.rmtree(folder, ignore_errors=True)
            write_animation(folder, X, F, names=names, fmt="obj")
            (folder / ".complete").write_text("ok\n")
            size = sum(p.stat().st_size for p in folder.glob("*.obj"))
            log(f"wrote {scheme} rung {k} as {X.shape[0]} OBJ files -> {folder} ({size / 1e6:.0f} MB)")
        if k < max(rungs):
            S, F, p = subdivide(F, X.shape[1])
            X = apply_all_frames(S, X)
            parent = parent[p]
    log(f"{scheme} ladder ready in {time.perf_counter() - t0:.1f} s")
