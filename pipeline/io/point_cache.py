"""Animations as time-sampled point caches a DCC reads: Alembic (``.abc``) and USD (``.usd`` / ``.usdc`` / ``.usda``).

One polygon mesh, its connectivity once and its points at every frame (sample ``k`` at time
``k / fps`` seconds; USD: time code ``k`` with ``timeCodesPerSecond = fps``). Alembic winds
faces clockwise, so our counter-clockwise faces are written reversed; USD keeps them
(``orientation = rightHanded``). Alembic is written through PyAlembic (``alembic3d``), USD
through ``usd-core``; without the one a suffix needs, one line names its ``pip install``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import atomic_path
from .extras import need
from .provenance import ID_KEY, check_replaceable

#: suffix -> the module it needs.
SUFFIXES = {".abc": "alembic3d", ".usd": "pxr", ".usdc": "pxr", ".usda": "pxr"}


def check_cache_destination(path) -> Path:
    """Refuse, before any work, a cache path that cannot be written (suffix, folder, dependency)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if path.is_dir():
        raise InputError(path, f"is a folder; give a file name ending in {', '.join(SUFFIXES)}")
    if suffix not in SUFFIXES:
        raise InputError(path, f"expected a point cache file name ending in {', '.join(SUFFIXES)}")
    existing = path.parent
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(path, f"cannot be written: {existing} is not a writable folder")
    need(SUFFIXES[suffix], path, f"writing {suffix}")
    check_replaceable(path)  # an existing file only when nearrigid wrote it
    return path


def write_point_cache(path, frames, faces, fps: float, name: str = "mesh") -> Path:
    """Write ``frames`` as a point cache, atomically, by the suffix of ``path``. Returns the path.

    Parameters
    ----------
    path : str or os.PathLike
        ``.abc``, ``.usd``, ``.usdc`` or ``.usda``.
    frames : (T, n, 3) float64
        Written as float32.
    faces : (m, 3) int64
        Counter-clockwise seen from outside (ours).
    fps : float
        Samples per second.
    name : str
        The mesh's name in the file (a valid identifier).
    """
    path = check_cache_destination(path)
    X = np.ascontiguousarray(frames, dtype=np.float32)
    F = np.ascontiguousarray(faces, dtype=np.int32)
    with atomic_path(path) as tmp:
        (_alembic if path.suffix.lower() == ".abc" else _usd)(tmp, X, F, float(fps), name)
        check_replaceable(path)  # again, just before the rename: the run may have taken minutes
    return path


def _alembic(path, X, F, fps: float, name: str) -> None:
    """``/name`` OPolyMesh, uniform time sampling ``1 / fps`` from 0, faces reversed (clockwise)."""
    abc = need("alembic3d", path, "writing .abc")
    import imath

    archive = abc.Abc.CreateArchiveWithInfo(str(path), ID_KEY, "point cache")  # our id (pipeline.io.provenance)
    index = archive.addTimeSampling(abc.AbcCoreAbstract.TimeSampling(1.0 / fps, 0.0))
    mesh = abc.AbcGeom.OPolyMesh(archive.getTop(), name, index)
    schema = mesh.getSchema()
    indices = imath.IntArrayFromBuffer(np.ascontiguousarray(F[:, ::-1].ravel()))
    counts = imath.IntArrayFromBuffer(np.full(len(F), 3, dtype=np.int32))
    for frame in X:  # samples
        schema.set(abc.AbcGeom.OPolyMeshSchemaSample(imath.V3fArrayFromBuffer(frame), indices, counts))
    del schema, mesh, archive  # the archive is written out when its last reference goes


def _usd(path, X, F, fps: float, name: str) -> None:
    """``/name`` Mesh with time-sampled points and extent; ``upAxis`` Y, time codes = frames."""
    need("pxr", path, f"writing {Path(path).suffix}")
    from pxr import Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateNew(str(path))
    stage.GetRootLayer().customLayerData = {ID_KEY: {"writer": "nearrigid transfer"}}  # our id (pipeline.io.provenance)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(fps)
    stage.SetFramesPerSecond(fps)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(len(X) - 1)
    mesh = UsdGeom.Mesh.Define(stage, f"/{name}")
    stage.SetDefaultPrim(mesh.GetPrim())
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(F), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(F.ravel()))
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    points, extent = mesh.CreatePointsAttr(), mesh.CreateExtentAttr()
    for k, frame in enumerate(X):  # samples
        code = Usd.TimeCode(k)
        points.Set(Vt.Vec3fArray.FromNumpy(frame), code)
        extent.Set(Vt.Vec3fArray.FromNumpy(np.stack([frame.min(axis=0), frame.max(axis=0)])), code)
    stage.GetRootLayer().Save()
