"""One polygon mesh of an Alembic archive (``.abc``, Ogawa) as world-space samples, through ``alembic3d``.

Runs in the reading child (:mod:`pipeline.io.cache_child`); :mod:`pipeline.io.cache_reader` turns
what it streams into an :class:`pipeline.animation.Animation`.

- Meshes are the archive's ``IPolyMesh`` objects, named by their full path (``/horse/horseShape``).
- Samples are the mesh's own sample times, in order; a mesh with one sample under animated
  transforms is sampled at the transforms' times.
- World space: the ``IXform`` ancestors' matrices at each sample time, child to root, stopping
  above one that does not inherit its parent's transform. Imath matrices act on row vectors.
- Points and corner order are the file's (Alembic's clockwise winding is turned round by the
  parent). ``kHeterogenousTopology`` meshes are checked sample by sample.
- Alembic has no up axis or unit field: the report says ``Y`` (Alembic's convention) and
  ``null`` metres per unit. Frames per second come from a uniform time sampling.

The python bindings resolve ``ISampleSelector(i)`` for an int ``i`` as a *time* of ``i``
seconds, so every sample is selected by its exact time.
"""

from __future__ import annotations

import numpy as np

from .cache_common import CacheProblem, choose_mesh, world_points

_MAGIC_OGAWA = b"Ogawa"
_MAGIC_HDF5 = b"\x89HDF\r\n\x1a\n"


def _walk(obj):
    for i in range(obj.getNumChildren()):
        child = obj.getChild(i)
        yield child
        yield from _walk(child)


def _xform_chain(obj):
    """The ``IXformSchema`` of every transform above ``obj``, nearest first."""
    from alembic3d import Abc, AbcGeom

    chain = []
    parent = obj.getParent()
    while parent.valid() and parent.getFullName() != "/":
        if AbcGeom.IXform.matches(parent.getMetaData()):
            chain.append(AbcGeom.IXform(parent, Abc.WrapExistingFlag.kWrapExisting).getSchema())
        parent = parent.getParent()
    return chain


def _times(schema) -> list[float]:
    ts = schema.getTimeSampling()
    return [float(ts.getSampleTime(i)) for i in range(schema.getNumSamples())]


def _fps(schema) -> float | None:
    kind = schema.getTimeSampling().getTimeSamplingType()
    if schema.getNumSamples() > 1 and kind.isUniform() and kind.getTimePerCycle() > 0:
        return 1.0 / float(kind.getTimePerCycle())
    return None


def _world(chain, time: float) -> np.ndarray:
    """The ``4 x 4`` row-vector local-to-world matrix of the chain at ``time``."""
    from alembic3d import Abc

    W = np.eye(4)
    sel = Abc.ISampleSelector(float(time))
    for xs in chain:
        m = xs.getValue(sel).getMatrix()
        W = W @ np.array([[m[i][j] for j in range(4)] for i in range(4)], dtype=np.float64)
        if not xs.getInheritsXforms(sel):
            break
    return W


class AlembicMesh:
    """One ``IPolyMesh``: ``n``, ``times``, sample 0's ``counts``/``indices``, ``meta``, :meth:`samples`."""

    def __init__(self, path: str, obj):
        from alembic3d import Abc, AbcGeom

        self.name = obj.getFullName()
        self.schema = AbcGeom.IPolyMesh(obj, Abc.WrapExistingFlag.kWrapExisting).getSchema()
        self.chain = _xform_chain(obj)
        times = _times(self.schema)
        moving = [xs for xs in self.chain if not xs.isConstant()]
        if len(times) <= 1 and moving:
            times = sorted({t for xs in moving for t in _times(xs)})
            fps = _fps(moving[0])
        else:
            fps = _fps(self.schema)
        self.times = times or [0.0]
        self.counts, self.indices, P = self._read(self.times[0])
        self.n = int(P.shape[0])
        self.meta = {"format": "alembic", "mesh": self.name, "times": self.times, "fps": fps,
                     "frames": None if fps is None else [round(t * fps, 6) for t in self.times],
                     "up_axis": "Y", "meters_per_unit": None, "winding": "clockwise"}

    def _read(self, time: float):
        from alembic3d import Abc

        sel = Abc.ISampleSelector(float(time))
        s = self.schema
        P = np.asarray(s.getPositionsProperty().getValue(sel), dtype=np.float64)
        counts = np.array(s.getFaceCountsProperty().getValue(sel), dtype=np.int32)
        indices = np.array(s.getFaceIndicesProperty().getValue(sel), dtype=np.int32)
        if P.ndim != 2 or P.shape[1] != 3:
            raise CacheProblem(f"{self.name}: positions are not 3D points (shape {P.shape})")
        return counts, indices, P

    def samples(self):
        """Yield each sample's ``(n, 3)`` float64 world-space points, in time order."""
        from alembic3d import AbcGeom

        varying = self.schema.getTopologyVariance() == AbcGeom.MeshTopologyVariance.kHeterogenousTopology
        for k, t in enumerate(self.times):
            if varying or k == 0:
                counts, indices, P = self._read(t)
            else:
                from alembic3d import Abc

                P = np.asarray(self.schema.getPositionsProperty().getValue(Abc.ISampleSelector(float(t))))
                counts, indices = self.counts, self.indices
            where = f"{self.name}: sample {k} (time {t:g} s)"
            if P.shape[0] != self.n:
                raise CacheProblem(f"{where} has {P.shape[0]} points, sample 0 has {self.n}; every sample "
                                   f"must share one connectivity")
            if not (np.array_equal(counts, self.counts) and np.array_equal(indices, self.indices)):
                raise CacheProblem(f"{where}: the faces differ from sample 0's (topology change); every "
                                   f"sample must share one connectivity")
            yield world_points(P, _world(self.chain, t))


def open_alembic_mesh(path: str, mesh: str | None) -> AlembicMesh:
    """Open ``path`` and pick its mesh (``mesh``, else the one animated one); see :func:`choose_mesh`."""
    from alembic3d import Abc, AbcGeom

    with open(path, "rb") as f:
        head = f.read(16)
    if head.startswith(_MAGIC_HDF5):
        raise CacheProblem("an HDF5 Alembic archive; only Ogawa archives are read (re-export it as Ogawa, "
                           "every current DCC's default)")
    if not head.startswith(_MAGIC_OGAWA):
        raise CacheProblem("not an Alembic (Ogawa) archive: the file does not start with 'Ogawa'")
    archive = Abc.IArchive(path)
    objects = {}
    for obj in _walk(archive.getTop()):
        if AbcGeom.IPolyMesh.matches(obj.getMetaData()):
            objects[obj.getFullName()] = obj
    candidates = []
    for name, obj in objects.items():
        schema = AbcGeom.IPolyMesh(obj, Abc.WrapExistingFlag.kWrapExisting).getSchema()
        moving = schema.getNumSamples() > 1 or any(not xs.isConstant() for xs in _xform_chain(obj))
        candidates.append((name, moving))
    found = AlembicMesh(path, objects[choose_mesh(candidates, mesh)])
    found.archive = archive  # keep the archive open while its objects are read
    return found
