"""Skinned, animated glTF 2.0 binary files (``.glb``): our own numpy packer and its reader.

One mesh (the reference pose, the input's vertex and face order, its vertex normals and, when
the rig has them, part colours as ``COLOR_0``), one skin whose joints are the rig's (at the
pivots, local +Y along the bones), one animation per clip of the rig (named after it, times
from 0) with a keyframe per input frame (every joint's local rotation; translation only for
joints whose translation moves, the root of rotation-only joints; ``LINEAR``). Coordinates are written
as they are: glTF calls +Y up, so an input modelled Z-up lies on its back in a glTF viewer
(Blender's importer turns +Y up into its +Z up). The frame rate is the key times' spacing
(``t / fps`` seconds) and ``scenes[0].extras.fps``.

:func:`read_glb` reads such a file back (any glTF 2.0 GLB with one skinned mesh and one
animation sampled at the same times in every channel), and :func:`skin_motions` evaluates the
written joint hierarchy: what a player shows at each key.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import atomic_file

_MAGIC, _JSON, _BIN = 0x46546C67, 0x4E4F534A, 0x004E4942
_FLOAT, _UBYTE, _USHORT, _UINT = 5126, 5121, 5123, 5125
_DTYPES = {_FLOAT: "<f4", _UBYTE: "u1", _USHORT: "<u2", _UINT: "<u4", 5120: "i1", 5122: "<i2"}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
#: A joint whose translation keys stay within this fraction of the rig's size of its bind
#: translation gets no translation channel (float32 keeps ~6e-8).
FIXED_TRANSLATION_RTOL = 1e-7


@dataclass(frozen=True, eq=False)
class GlbAnimation:
    """What :func:`read_glb` finds in a skinned, animated GLB.

    Attributes
    ----------
    positions : (n, 3) float32
    faces : (m, 3) int64
    joints : (n, 4) int64
        Skin joint index (position in the skin's joint list) per influence.
    weights : (n, 4) float32
    joint_names : list of str
    parents : (K,) int64
        Parent in the skin's joint list, ``-1`` for a root.
    rest_local : (K, 4, 4) float64
        Each joint node's own (unanimated) local matrix.
    inverse_bind : (K, 4, 4) float64
    times : (T,) float32
        Key times in seconds.
    rotations : (K, T, 4) float32
        Local rotation keys ``(x, y, z, w)``; a joint without a channel repeats its rest value.
    translations : (K, T, 3) float32
    interpolation : set of str
    fps : float or None
        ``scenes[0].extras.fps``.
    animation_names : list of str
        Every animation (clip) in the file; the keys above are of the one read.
    normals : (n, 3) float32 or None
    colors : (n, 3) or (n, 4) float32 or None
        ``COLOR_0``.
    """

    positions: np.ndarray
    faces: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    joint_names: list
    parents: np.ndarray
    rest_local: np.ndarray
    inverse_bind: np.ndarray
    times: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    interpolation: set
    fps: float | None
    animation_names: list = field(default_factory=list)
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None


class _Packer:
    """Buffer views and accessors over one binary chunk, every view 4-byte aligned."""

    def __init__(self):
        self.blobs: list[bytes] = []
        self.size = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, kind: str, component: int, target: int | None = None,
            bounds: bool = False) -> int:
        data = np.ascontiguousarray(array, dtype=_DTYPES[component])
        raw = data.tobytes()
        view = {"buffer": 0, "byteOffset": self.size, "byteLength": len(raw)}
        if target is not None:
            view["target"] = target
        self.views.append(view)
        pad = (-len(raw)) % 4
        self.blobs += [raw, b"\0" * pad]
        self.size += len(raw) + pad
        acc = {"bufferView": len(self.views) - 1, "componentType": component,
               "count": int(data.shape[0]), "type": kind}
        if bounds:
            flat = data.reshape(data.shape[0], -1)
            acc["min"] = [_num(v) for v in flat.min(axis=0)]
            acc["max"] = [_num(v) for v in flat.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def _num(v):
    # A float32 value printed as the float64 holding it exactly: the validator compares bounds
    # with the stored data bit for bit.
    return int(v) if np.issubdtype(type(v), np.integer) else float(v)


def _skin_attributes(rig, n: int):
    """``JOINTS_0`` / ``WEIGHTS_0``: four slots, unused ones joint 0, float32 rows summing to 1."""
    J4 = np.zeros((n, 4), dtype=np.int64)
    W4 = np.zeros((n, 4), dtype=np.float32)
    J4[:, :rig.skin_joints.shape[1]] = rig.skin_joints
    W4[:, :rig.skin_weights.shape[1]] = rig.skin_weights
    J4[W4 == 0] = 0
    # Sum to 1 in float32 (the validator's check): the largest weight takes the round-off.
    big = np.argmax(W4, axis=1)
    W4[np.arange(n), big] = 0
    W4[np.arange(n), big] = np.float32(1) - W4.sum(axis=1, dtype=np.float32)
    return J4, W4


def _mesh(pk: _Packer, rest, faces, rig) -> dict:
    """The mesh's one primitive: positions, normals, colours (when the rig has them), skin."""
    n, K = len(rest), rig.n_joints
    J4, W4 = _skin_attributes(rig, n)
    from nearrigid.geometry import vertex_normals

    normals = rig.normals if rig.normals is not None else vertex_normals(rest, faces)
    attrs = {"POSITION": pk.add(rest.astype(np.float32), "VEC3", _FLOAT, _ARRAY_BUFFER, bounds=True),
             "NORMAL": pk.add(np.asarray(normals, dtype=np.float64), "VEC3", _FLOAT, _ARRAY_BUFFER)}
    if rig.colors is not None:
        attrs["COLOR_0"] = pk.add(np.clip(rig.colors, 0.0, 1.0), "VEC3", _FLOAT, _ARRAY_BUFFER)
    attrs["JOINTS_0"] = pk.add(J4, "VEC4", _UBYTE if K <= 256 else _USHORT, _ARRAY_BUFFER)
    attrs["WEIGHTS_0"] = pk.add(W4, "VEC4", _FLOAT, _ARRAY_BUFFER)
    idx = pk.add(faces.reshape(-1), "SCALAR", _USHORT if n <= 65535 else _UINT, _ELEMENT_ARRAY_BUFFER, bounds=True)
    prim = {"attributes": attrs, "indices": idx, "mode": 4}
    if rig.colors is not None:
        prim["material"] = 0
    return {"name": "mesh", "primitives": [prim]}


def _joint_nodes(rig) -> list:
    """One node per joint: its bind pose relative to its parent (translation, rotation)."""
    from nearrigid.rotations import matrix_quaternions

    parents = np.asarray(rig.parents, dtype=np.int64)
    local_bind = rig.local_bind()
    rest_q = matrix_quaternions(local_bind[:, :3, :3])
    nodes = []
    for k in range(rig.n_joints):  # joints (tens)
        node = {"name": rig.names[k], "translation": [float(v) for v in local_bind[k, :3, 3].astype(np.float32)]}
        if not np.allclose(rest_q[k], [0, 0, 0, 1], rtol=0, atol=1e-12):
            node["rotation"] = [float(v) for v in rest_q[k].astype(np.float32)]
        kids = [int(c) for c in np.flatnonzero(parents == k)]
        if kids:
            node["children"] = kids
        nodes.append(node)
    return nodes


def _animation(pk: _Packer, rig, fps: float, clip) -> dict:
    """One clip's glTF animation, times from 0: a rotation channel per joint; a translation channel
    only where the keys move (the root of a rig with rotation-only joints), so a player shows
    fixed bone lengths."""
    K = rig.n_joints
    sl = slice(clip.start, clip.stop)
    times = pk.add(np.arange(clip.stop - clip.start, dtype=np.float64) / float(fps), "SCALAR", _FLOAT, bounds=True)
    rest_t = rig.local_bind()[:, :3, 3]
    size = float(np.abs(rig.bind[:, :3, 3]).max()) or 1.0
    samplers, channels = [], []
    for k in range(K):  # joints (tens)
        # Judged over every clip, so all clips of a joint animate the same channels.
        moving = np.abs(rig.translations[k] - rest_t[k]).max() > FIXED_TRANSLATION_RTOL * size
        for path, keys, kind in (("rotation", rig.rotations[k, sl], "VEC4"), ("translation", rig.translations[k, sl], "VEC3")):
            if path == "translation" and not moving:
                continue
            out = pk.add(np.asarray(keys, dtype=np.float64), kind, _FLOAT)
            samplers.append({"input": times, "output": out, "interpolation": "LINEAR"})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": k, "path": path}})
    return {"name": clip.name, "samplers": samplers, "channels": channels}


def _container(gltf: dict, pk: _Packer) -> bytes:
    text = json.dumps(gltf, separators=(",", ":")).encode("utf-8")
    text += b" " * ((-len(text)) % 4)
    binary = b"".join(pk.blobs)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return b"".join([struct.pack("<III", _MAGIC, 2, total), struct.pack("<II", len(text), _JSON), text,
                     struct.pack("<II", len(binary), _BIN), binary])


def glb_bytes(rest, faces, rig, fps: float, generator: str = "nearrigid") -> bytes:
    """Pack a skinned animation into GLB bytes.

    Parameters
    ----------
    rest : (n, 3) float64
        Bind-pose vertices (written as float32).
    faces : (m, 3) int64
    rig : nearrigid.rig.rig.Rig
        Joints, bind pose, keys and skin (at most 4 influences per vertex); its normals (else
        computed from ``rest``) and vertex colours (``COLOR_0`` with a plain material) if any.
    fps : float
        Keys at ``t / fps`` seconds.
    generator : str

    Returns
    -------
    bytes
    """
    rest = np.asarray(rest, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    K = rig.n_joints
    pk = _Packer()
    mesh = _mesh(pk, rest, faces, rig)
    ibm = np.linalg.inv(np.asarray(rig.bind, dtype=np.float64))
    ibm_acc = pk.add(np.ascontiguousarray(ibm.transpose(0, 2, 1)).reshape(K, 16), "MAT4", _FLOAT)
    animations = [_animation(pk, rig, fps, clip) for clip in rig.all_clips()]
    roots = [int(k) for k in np.flatnonzero(np.asarray(rig.parents) < 0)]
    gltf = {
        "asset": {"version": "2.0", "generator": generator, "extras": {"nearrigid": {"writer": generator}}},
        "scene": 0,
        "scenes": [{"name": "nearrigid", "nodes": [K] + roots, "extras": {"fps": float(fps)}}],
        "nodes": _joint_nodes(rig) + [{"name": "mesh", "mesh": 0, "skin": 0}],
        "meshes": [mesh],
        "skins": [{"name": "parts", "joints": list(range(K)), "inverseBindMatrices": ibm_acc, "skeleton": roots[0]}],
        "animations": animations,
        "accessors": pk.accessors,
        "bufferViews": pk.views,
        "buffers": [{"byteLength": pk.size}],
    }
    if rig.colors is not None:  # white base colour times COLOR_0: the part colours
        gltf["materials"] = [{"name": "parts", "pbrMetallicRoughness": {"metallicFactor": 0.0, "roughnessFactor": 0.8}}]
    return _container(gltf, pk)


def write_glb(path, *args, **kwargs) -> Path:
    """:func:`glb_bytes` written atomically to ``path``. Returns the path.

    Through :func:`pipeline.io.atomic.atomic_file` with ``cleanup``: a ``NAME.tmp-*`` left beside
    ``path`` by a killed export is removed first.
    """
    data = glb_bytes(*args, **kwargs)
    with atomic_file(path, "wb", cleanup=True) as f:
        f.write(data)
    return Path(path)


# ------------------------------------------------------------------------------------ reading


def _chunks(data: bytes, path) -> tuple[dict, bytes]:
    if len(data) < 20:
        raise InputError(path, "not a GLB file (too short)")
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != _MAGIC or version != 2 or length > len(data):
        raise InputError(path, "not a glTF 2.0 binary (.glb) file")
    off, doc, binary = 12, None, b""
    while off + 8 <= length:
        size, kind = struct.unpack_from("<II", data, off)
        body = data[off + 8:off + 8 + size]
        if kind == _JSON:
            doc = json.loads(body.decode("utf-8"))
        elif kind == _BIN:
            binary = body
        off += 8 + size
    if doc is None:
        raise InputError(path, "GLB has no JSON chunk")
    return doc, binary


def _accessor(doc: dict, binary: bytes, i: int) -> np.ndarray:
    acc = doc["accessors"][i]
    view = doc["bufferViews"][acc["bufferView"]]
    dtype = np.dtype(_DTYPES[acc["componentType"]])
    width = _WIDTH[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    stride = view.get("byteStride", width * dtype.itemsize)
    count = acc["count"]
    raw = np.frombuffer(binary, dtype=np.uint8, count=stride * (count - 1) + width * dtype.itemsize, offset=start)
    if stride == width * dtype.itemsize:
        return raw.view(dtype).reshape(count, width).copy()
    rows = np.lib.stride_tricks.as_strided(raw, shape=(count, width * dtype.itemsize), strides=(stride, 1))
    return np.ascontiguousarray(rows).view(dtype).reshape(count, width)


def _trs(rotation, translation, scale=None) -> np.ndarray:
    """``(..., 4, 4)`` matrices ``T R S`` from quaternions ``(..., 4)`` and translations ``(..., 3)``."""
    from nearrigid.rotations import quaternion_matrices

    R = quaternion_matrices(rotation)
    out = np.zeros(R.shape[:-2] + (4, 4))
    out[..., :3, :3] = R if scale is None else R * np.asarray(scale)[..., None, :]
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def _animation_index(doc: dict, animation, path) -> int:
    names = [a.get("name", "") for a in doc.get("animations", [])]
    if isinstance(animation, str):
        if animation not in names:
            raise InputError(path, f"no animation named {animation!r} (it has {', '.join(map(repr, names)) or 'none'})")
        return names.index(animation)
    if not -len(names) <= int(animation) < len(names):
        raise InputError(path, f"no animation {animation} (it has {len(names)})")
    return int(animation) % len(names)


def read_glb(path, animation: int | str = 0) -> GlbAnimation:
    """Read a skinned, animated GLB (see the module docstring): its mesh, skin and one animation.

    ``animation`` picks the animation (clip) by index or by name; ``animation_names`` lists them.

    Raises
    ------
    InputError
        Not a GLB, or no skinned mesh / animation in the expected form.
    """
    path = Path(path)
    doc, binary = _chunks(path.read_bytes(), path)
    which = _animation_index(doc, animation, path)
    try:
        node_mesh = next(nd for nd in doc["nodes"] if "mesh" in nd and "skin" in nd)
        prim = doc["meshes"][node_mesh["mesh"]]["primitives"][0]
        skin = doc["skins"][node_mesh["skin"]]
        attrs = prim["attributes"]
        positions = _accessor(doc, binary, attrs["POSITION"]).astype(np.float32)
        faces = _accessor(doc, binary, prim["indices"]).reshape(-1, 3).astype(np.int64)
        joints = _accessor(doc, binary, attrs["JOINTS_0"]).astype(np.int64)
        weights = _accessor(doc, binary, attrs["WEIGHTS_0"]).astype(np.float32)
        extra = {key: _accessor(doc, binary, attrs[name]).astype(np.float32)
                 for key, name in (("normals", "NORMAL"), ("colors", "COLOR_0")) if name in attrs}
        joint_nodes = list(skin["joints"])
        K = len(joint_nodes)
        slot = {node: k for k, node in enumerate(joint_nodes)}
        parents = np.full(K, -1, dtype=np.int64)
        for i, nd in enumerate(doc["nodes"]):
            for ch in nd.get("children", []):
                if ch in slot and i in slot:
                    parents[slot[ch]] = slot[i]
        rest_rot = np.array([doc["nodes"][j].get("rotation", [0, 0, 0, 1]) for j in joint_nodes], dtype=np.float64)
        rest_tr = np.array([doc["nodes"][j].get("translation", [0, 0, 0]) for j in joint_nodes], dtype=np.float64)
        rest_sc = np.array([doc["nodes"][j].get("scale", [1, 1, 1]) for j in joint_nodes], dtype=np.float64)
        rest_local = _trs(rest_rot, rest_tr, rest_sc)
        inverse_bind = _accessor(doc, binary, skin["inverseBindMatrices"]).reshape(K, 4, 4).transpose(0, 2, 1)
        anim = doc["animations"][which]
        times = None
        interp = set()
        keyed = {}
        for chn in anim["channels"]:
            smp = anim["samplers"][chn["sampler"]]
            interp.add(smp.get("interpolation", "LINEAR"))
            t = _accessor(doc, binary, smp["input"]).ravel()
            if times is None:
                times = t
            elif not np.array_equal(times, t):
                raise InputError(path, "animation channels are keyed at different times")
            node = chn["target"]["node"]
            if node in slot:
                keyed[(slot[node], chn["target"]["path"])] = _accessor(doc, binary, smp["output"])
    except (KeyError, IndexError, StopIteration, TypeError, ValueError) as exc:
        raise InputError(path, f"not a skinned, animated glTF this reader understands ({type(exc).__name__}: {exc})") from None
    T = len(times)
    rot = np.repeat(rest_rot[:, None], T, axis=1).astype(np.float32)
    tr = np.repeat(rest_tr[:, None], T, axis=1).astype(np.float32)
    for (k, kind), vals in keyed.items():
        if kind == "rotation":
            rot[k] = vals
        elif kind == "translation":
            tr[k] = vals
    fps = (doc.get("scenes") or [{}])[doc.get("scene", 0)].get("extras", {}).get("fps")
    return GlbAnimation(positions=positions, faces=faces, joints=joints, weights=weights,
                        joint_names=[doc["nodes"][j].get("name", "") for j in joint_nodes], parents=parents,
                        rest_local=rest_local, inverse_bind=inverse_bind, times=times, rotations=rot,
                        translations=tr, interpolation=interp, fps=fps,
                        animation_names=[a.get("name", "") for a in doc.get("animations", [])], **extra)


def skin_motions(glb: GlbAnimation):
    """Skinning transforms ``x_t = R p + t`` of every joint at every key, from the file's hierarchy.

    Parameters
    ----------
    glb : GlbAnimation

    Returns
    -------
    R : (K, T, 3, 3) float64
    t : (K, T, 3) float64
        ``global_joint(t) @ inverse_bind`` of every joint, the matrix a glTF player applies.
    """
    K, T = glb.rotations.shape[:2]
    local = _trs(glb.rotations.astype(np.float64), glb.translations.astype(np.float64))
    G = np.empty((K, T, 4, 4))
    done = np.zeros(K, dtype=bool)
    while not done.all():  # joints in hierarchy order (tens of passes at most)
        ready = np.flatnonzero(~done & ((glb.parents < 0) | done[np.maximum(glb.parents, 0)]))
        if ready.size == 0:
            raise ValueError("joint hierarchy has a cycle")
        for k in ready:
            p = glb.parents[k]
            G[k] = local[k] if p < 0 else G[p] @ local[k]
            done[k] = True
    S = G @ glb.inverse_bind[:, None]
    return S[..., :3, :3], S[..., :3, 3]
