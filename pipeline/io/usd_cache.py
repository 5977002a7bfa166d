"""One ``UsdGeom.Mesh`` of a USD stage (``.usd/.usda/.usdc/.usdz``) as world-space samples, through ``pxr``.

Runs in the reading child (:mod:`pipeline.io.cache_child`); :mod:`pipeline.io.cache_reader` turns
what it streams into an :class:`pipeline.animation.Animation`.

- Meshes are the stage's ``Mesh`` prims (``stage.Traverse()``: active, defined, loaded), named
  by prim path (``/root/horse/horse``).
- Samples are the time codes of the mesh's ``points``, in order; ``points`` with no time
  samples under animated transforms are sampled at the transforms' time codes; a mesh with
  neither is one frame at the default time.
- World space: ``UsdGeom.XformCache(time).GetLocalToWorldTransform(prim)`` at each time code
  (the mesh's own ops included; Gf matrices act on row vectors).
- ``faceVertexCounts``/``faceVertexIndices`` as authored; ``orientation = "leftHanded"`` is
  reported so the parent turns the winding round. Time-sampled topology is checked per sample.
- The report gets the stage's ``upAxis``, ``metersPerUnit``, ``timeCodesPerSecond`` and
  ``framesPerSecond`` and every time code. Points stay in the stage's units and axes (as every
  other reader leaves its file's).
"""

from __future__ import annotations

import numpy as np

from .cache_common import CacheProblem, choose_mesh, world_points

_CRATE = b"PXR-USDC"
_ASCII = b"#usda "
_ZIP = b"PK\x03\x04"


def _check_magic(path: str) -> None:
    with open(path, "rb") as f:
        head = f.read(8)
    ext = path.lower().rsplit(".", 1)[-1]
    allowed = {"usdc": (_CRATE,), "usda": (_ASCII,), "usdz": (_ZIP,), "usd": (_CRATE, _ASCII)}[ext]
    if not any(head.startswith(m) for m in allowed):
        names = {_CRATE: "'PXR-USDC' (crate)", _ASCII: "'#usda' (text)", _ZIP: "a zip header (usdz)"}
        raise CacheProblem(f"not a .{ext} file: it does not start with " + " or ".join(names[m] for m in allowed))


def _transform_times(prim) -> list[float]:
    from pxr import UsdGeom

    times = set()
    while prim and prim.GetPath().pathString != "/":
        if prim.IsA(UsdGeom.Xformable):
            times.update(UsdGeom.Xformable(prim).GetTimeSamples())
        prim = prim.GetParent()
    return sorted(times)


class UsdMesh:
    """One ``Mesh`` prim: ``n``, ``times``, sample 0's ``counts``/``indices``, ``meta``, :meth:`samples`."""

    def __init__(self, stage, prim):
        from pxr import Usd, UsdGeom

        self.stage, self.prim, self.mesh = stage, prim, UsdGeom.Mesh(prim)
        self.name = prim.GetPath().pathString
        times = list(self.mesh.GetPointsAttr().GetTimeSamples())
        if len(times) <= 1:
            times = _transform_times(prim) or times
        self.codes = [Usd.TimeCode(t) for t in times] or [Usd.TimeCode.Default()]
        self.times = [float(t) for t in times] or [None]
        self.counts, self.indices, P = self._read(self.codes[0])
        self.n = int(P.shape[0])
        left = self.mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded
        self.meta = {"format": "usd", "mesh": self.name, "time_codes": self.times,
                     "time_codes_per_second": float(stage.GetTimeCodesPerSecond()),
                     "fps": float(stage.GetFramesPerSecond()),
                     "up_axis": str(UsdGeom.GetStageUpAxis(stage)),
                     "meters_per_unit": float(UsdGeom.GetStageMetersPerUnit(stage)),
                     "winding": "clockwise" if left else "counter-clockwise"}

    def _read(self, code):
        P = self.mesh.GetPointsAttr().Get(code)
        counts = self.mesh.GetFaceVertexCountsAttr().Get(code)
        indices = self.mesh.GetFaceVertexIndicesAttr().Get(code)
        if P is None or counts is None or indices is None:
            raise CacheProblem(f"{self.name}: points, faceVertexCounts or faceVertexIndices not authored")
        return np.array(counts, dtype=np.int32), np.array(indices, dtype=np.int32), np.asarray(P, dtype=np.float64)

    def samples(self):
        """Yield each time code's ``(n, 3)`` float64 world-space points, in time order."""
        from pxr import UsdGeom

        varying = (self.mesh.GetFaceVertexCountsAttr().GetNumTimeSamples() > 1
                   or self.mesh.GetFaceVertexIndicesAttr().GetNumTimeSamples() > 1)
        points = self.mesh.GetPointsAttr()
        for k, code in enumerate(self.codes):
            if varying:
                counts, indices, P = self._read(code)
            else:
                counts, indices = self.counts, self.indices
                P = np.asarray(points.Get(code), dtype=np.float64)
            where = f"{self.name}: sample {k} (time code {self.times[k]})"
            if P.ndim != 2 or P.shape[0] != self.n:
                raise CacheProblem(f"{where} has {P.shape[0] if P.ndim else 0} points, sample 0 has {self.n}; "
                                   f"every sample must share one connectivity")
            if not (np.array_equal(counts, self.counts) and np.array_equal(indices, self.indices)):
                raise CacheProblem(f"{where}: the faces differ from sample 0's (topology change); every "
                                   f"sample must share one connectivity")
            M = UsdGeom.XformCache(code).GetLocalToWorldTransform(self.prim)
            yield world_points(P, np.array(M))


def open_usd_mesh(path: str, mesh: str | None) -> UsdMesh:
    """Open the stage at ``path`` and pick its mesh (``mesh``, else the one animated one); see :func:`choose_mesh`."""
    from pxr import Usd, UsdGeom

    _check_magic(path)
    stage = Usd.Stage.Open(path, Usd.Stage.LoadAll)
    if stage is None:
        raise CacheProblem("cannot open it as a USD stage")
    prims = {p.GetPath().pathString: p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)}
    candidates = []
    for name, prim in prims.items():
        moving = (UsdGeom.Mesh(prim).GetPointsAttr().GetNumTimeSamples() > 1
                  or len(_transform_times(prim)) > 1)
        candidates.append((name, moving))
    return UsdMesh(stage, prims[choose_mesh(candidates, mesh)])
