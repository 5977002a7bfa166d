"""A rig (:class:`nearrigid.rig.rig.Rig`) as UsdSkel: ``.usd`` / ``.usda`` / ``.usdc`` (OpenUSD, ``usd-core``).

Layout of the written stage (``upAxis`` Y as glTF, ``metersPerUnit`` given, time codes = frames,
``timeCodesPerSecond`` = fps)::

    /Rig                 SkelRoot (default prim)
      Skeleton           joints (paths from the parents), jointNames (the rig's own names),
                         bindTransforms (world), restTransforms (local), skel:animationSource
        Animation        SkelAnimation: rotations, translations, scales, one sample per frame
      Mesh               the reference pose, normals, primvars:part (per face), skel:skeleton,
                         primvars:skel:jointIndices / jointWeights (elementSize J), geomBindTransform
        part_00 ...      one GeomSubset per part (family "part", a partition of the faces)
      Clips/NAME         with several clips: one SkelAnimation per clip, time codes from 0

Joint paths must be USD identifiers: a name like ``leg_front.L.2`` becomes ``leg_front_L_2``
(made unique among its siblings); ``jointNames`` keeps the original. UsdSkel wants parents
before children, so joints are written in breadth-first order (:func:`joint_order`).

:func:`baked_frames` plays a written file with OpenUSD's own skinning (``UsdSkel.BakeSkinning``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .extras import need

SUFFIXES = (".usd", ".usda", ".usdc")


def joint_order(parents) -> np.ndarray:
    """``(K,)`` joints breadth-first from the roots: every parent before its children."""
    parents = np.asarray(parents, dtype=np.int64)
    order = list(np.flatnonzero(parents < 0))
    i = 0
    while i < len(order):  # joints (tens)
        order += list(np.flatnonzero(parents == order[i]))
        i += 1
    if len(order) != len(parents):
        raise ValueError("joint hierarchy has a cycle")
    return np.asarray(order, dtype=np.int64)


def joint_paths(names, parents) -> list:
    """USD joint paths (``a/b/c`` tokens) of the rig's joints, in the rig's order."""
    from pxr import Tf

    parents = np.asarray(parents, dtype=np.int64)
    paths = [""] * len(parents)
    taken = set()
    for k in joint_order(parents):
        base = Tf.MakeValidIdentifier(str(names[k]) or "joint")
        prefix = "" if parents[k] < 0 else paths[parents[k]] + "/"
        name, i = base, 2
        while prefix + name in taken:
            name, i = f"{base}_{i}", i + 1
        paths[k] = prefix + name
        taken.add(paths[k])
    return paths


def _mat(M):
    """Our column-vector ``(..., 4, 4)`` matrices as USD's row-vector ``Matrix4dArray``."""
    from pxr import Vt

    return Vt.Matrix4dArray.FromNumpy(np.ascontiguousarray(np.swapaxes(M, -1, -2).reshape(-1, 4, 4)))


def _animation(stage, path, tokens, rotations, translations, start: int = 0):
    """A SkelAnimation with one sample per frame (time codes ``0 .. T-1``) of ``(K, T, ...)`` keys."""
    from pxr import Usd, UsdSkel, Vt

    anim = UsdSkel.Animation.Define(stage, path)
    anim.CreateJointsAttr(tokens)
    rot, tra, sca = anim.CreateRotationsAttr(), anim.CreateTranslationsAttr(), anim.CreateScalesAttr()
    ones = Vt.Vec3hArray.FromNumpy(np.ones((len(tokens), 3), dtype=np.float16))
    q = np.ascontiguousarray(rotations.transpose(1, 0, 2), dtype=np.float32)  # (T, K, 4) x y z w
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    t = np.ascontiguousarray(translations.transpose(1, 0, 2), dtype=np.float32)
    for f in range(q.shape[0]):  # frames
        code = Usd.TimeCode(f - start)
        rot.Set(Vt.QuatfArray.FromNumpy(q[f]), code)
        tra.Set(Vt.Vec3fArray.FromNumpy(t[f]), code)
        sca.Set(ones, code)
    return anim


def _mesh(stage, path, rest, faces, labels, J, W, skel_path, normals=None):
    """The bound mesh: points, normals (``None``: from the faces), part primvar and subsets, skin primvars."""
    from pxr import Gf, Sdf, UsdGeom, UsdSkel, Vt

    from nearrigid.geometry import vertex_normals

    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(rest, dtype=np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(faces.ravel(), dtype=np.int32)))
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)  # counter-clockwise, as ours
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    normals = vertex_normals(rest, faces) if normals is None else normals
    mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(normals, dtype=np.float32)))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    lo, hi = rest.min(axis=0), rest.max(axis=0)
    mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([lo, hi]).astype(np.float32)))
    part = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("part", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.uniform)
    part.Set(Vt.IntArray.FromNumpy(np.ascontiguousarray(labels, dtype=np.int32)))
    K = int(labels.max()) + 1 if len(labels) else 0
    width = max(2, len(str(K - 1)))
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(K + 1))
    for k in range(K):  # parts
        UsdGeom.Subset.CreateGeomSubset(mesh, f"part_{k:0{width}d}", UsdGeom.Tokens.face,
                                        Vt.IntArray.FromNumpy(np.sort(order[bounds[k]:bounds[k + 1]]).astype(np.int32)),
                                        "part", UsdGeom.Tokens.partition)
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skel_path])
    binding.CreateJointIndicesPrimvar(False, J.shape[1]).Set(Vt.IntArray.FromNumpy(J.astype(np.int32).ravel()))
    binding.CreateJointWeightsPrimvar(False, J.shape[1]).Set(Vt.FloatArray.FromNumpy(W.astype(np.float32).ravel()))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    return mesh


def _skin(rig, order):
    """Skin influences in the written joint order, zero weights on joint 0, rows summing to 1 in float32."""
    slot = np.empty(len(order), dtype=np.int64)
    slot[order] = np.arange(len(order))
    J = slot[np.asarray(rig.skin_joints, dtype=np.int64)]
    W = np.asarray(rig.skin_weights, dtype=np.float64)
    J = np.where(W > 0, J, 0)
    W = (W / W.sum(axis=1, keepdims=True)).astype(np.float32)
    return J, W


def usd_rig_stage(stage, rest, faces, labels, rig, fps: float, meters_per_unit: float = 1.0, generator: str = "nearrigid"):
    """Author the rig (see the module docstring) on an empty ``Usd.Stage``."""
    from pxr import UsdGeom, UsdSkel

    rest, faces = np.asarray(rest, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    labels = np.asarray(labels, dtype=np.int64)
    order = joint_order(rig.parents)
    paths = joint_paths(rig.names, rig.parents)
    tokens = [paths[k] for k in order]
    T = rig.n_frames
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, float(meters_per_unit))
    stage.SetTimeCodesPerSecond(float(fps))
    stage.SetFramesPerSecond(float(fps))
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(max(T - 1, 0))
    stage.GetRootLayer().documentation = f"written by {generator}"
    stage.GetRootLayer().customLayerData = {"nearrigid": {"writer": generator}}  # our id (pipeline.io.provenance)
    root = UsdSkel.Root.Define(stage, "/Rig")
    stage.SetDefaultPrim(root.GetPrim())
    skel = UsdSkel.Skeleton.Define(stage, "/Rig/Skeleton")
    skel.CreateJointsAttr(tokens)
    skel.CreateJointNamesAttr([str(rig.names[k]) for k in order])
    skel.CreateBindTransformsAttr(_mat(np.asarray(rig.bind)[order]))
    skel.CreateRestTransformsAttr(_mat(rig.local_bind()[order]))
    rot, tra = np.asarray(rig.rotations)[order], np.asarray(rig.translations)[order]
    anim = _animation(stage, "/Rig/Skeleton/Animation", tokens, rot, tra)
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    J, W = _skin(rig, order)
    _mesh(stage, "/Rig/Mesh", rest, faces, labels, J, W, skel.GetPath(), normals=rig.normals)
    clips = rig.all_clips()
    if len(clips) > 1:
        for c in clips:
            from pxr import Tf

            clip = _animation(stage, f"/Rig/Clips/{Tf.MakeValidIdentifier(c.name)}", tokens,
                              rot[:, c.start:c.stop], tra[:, c.start:c.stop])
            clip.GetPrim().SetCustomDataByKey("nearrigid:clip", {"name": c.name, "start": c.start, "stop": c.stop})
    return stage


def write_usd_rig(path, rest, faces, labels, rig, fps: float, meters_per_unit: float = 1.0,
                  generator: str = "nearrigid") -> Path:
    """Write the rig as ``.usd`` (binary crate), ``.usdc`` or ``.usda`` atomically. Returns the path.

    Parameters
    ----------
    path : str or os.PathLike
    rest : (n, 3) float64
        The bind pose (the reference frame), written as float32.
    faces : (m, 3) int64
    labels : (m,) int64
        Part of every face (the ``part`` primvar and the subsets).
    rig : nearrigid.rig.rig.Rig
    fps : float
        Time codes per second; one time code per frame.
    meters_per_unit : float
    generator : str
    """
    path = Path(path)
    need("pxr", path, f"writing {path.suffix}")
    from pxr import Usd

    with atomic_path(path) as tmp:
        stage = Usd.Stage.CreateNew(str(tmp))
        usd_rig_stage(stage, rest, faces, labels, rig, fps, meters_per_unit, generator)
        stage.GetRootLayer().Save()
        del stage
    return path


def baked_frames(path):
    """OpenUSD's own skinning of a written rig: ``UsdSkel.BakeSkinning`` on a copy of the file's layer.

    Returns
    -------
    rest : (n, 3) float64
        The mesh's authored points.
    frames : (T, n, 3) float64
        The baked points at every time sample of the skinned mesh, in time order.
    times : (T,) float64
    """
    need("pxr", path, "reading .usd")
    from pxr import Sdf, Usd, UsdGeom, UsdSkel

    layer = Sdf.Layer.CreateAnonymous(".usda")
    layer.TransferContent(Sdf.Layer.FindOrOpen(str(path)))
    stage = Usd.Stage.Open(layer)
    mesh = next(UsdGeom.Mesh(p) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)
                and UsdSkel.BindingAPI(p).GetSkeletonRel().GetTargets())
    rest = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
    for root in (UsdSkel.Root(p) for p in stage.Traverse() if p.IsA(UsdSkel.Root)):
        if not UsdSkel.BakeSkinning(root):
            raise RuntimeError(f"UsdSkel.BakeSkinning failed on {path}")
    times = np.asarray(mesh.GetPointsAttr().GetTimeSamples(), dtype=np.float64)
    frames = np.stack([np.asarray(mesh.GetPointsAttr().Get(t), dtype=np.float64) for t in times])
    return rest, frames, times
