"""Helpers the tests share: meshes, motions, readers and the glTF validator (plain functions, no fixtures).

Fixtures live in conftest.py and build on these; no test module imports another test module.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

# The benchmarks and the tests look for the shared animations the same way.
sys.path.insert(0, str(ROOT / "scripts"))
from benchlib import default_data  # noqa: E402

SHARED_DATA = default_data()


def random_rotation(rng) -> np.ndarray:
    """A uniformly random ``(3, 3)`` rotation (normalised Gaussian quaternion)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def read_plain_obj(path: Path):
    """Vertices and 0-based faces of a plain triangle OBJ (``v x y z`` / ``f i j k`` lines only).

    Deliberately independent of ``pipeline.io.readers``: tests of other modules should not fail
    because of a reader bug, and the reader's own tests compare against a line-by-line parse.
    """
    lines = Path(path).read_text().splitlines()
    V = np.array(" ".join(line[2:] for line in lines if line.startswith("v ")).split(), dtype=np.float64)
    F = np.array(" ".join(line[2:] for line in lines if line.startswith("f ")).split(), dtype=np.int64)
    return V.reshape(-1, 3), F.reshape(-1, 3) - 1


def grid(nx: int, ny: int):
    """``nx x ny`` unit quads, two triangles each; returns V, F and the (x, y) cell of each face.

    Face ``c`` and face ``m + c`` (``m = nx ny``) are the two halves of cell ``c`` (cells x-major).
    """
    xs, ys = np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), indexing="ij")
    V = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)]).astype(np.float64)
    vid = np.arange(V.shape[0]).reshape(nx + 1, ny + 1)
    cx, cy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    cx, cy = cx.ravel(), cy.ravel()
    a, b, c, d = vid[cx, cy], vid[cx + 1, cy], vid[cx + 1, cy + 1], vid[cx, cy + 1]
    F = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return V, F, np.concatenate([cx, cx]), np.concatenate([cy, cy])


def grid_paired(nx: int, ny: int):
    """The :func:`grid` mesh with the two halves of cell ``c`` at faces ``2c`` and ``2c + 1``; returns V, F."""
    V, F, _, _ = grid(nx, ny)
    return V, F.reshape(2, -1, 3).transpose(1, 0, 2).reshape(-1, 3)


def subdivide(V, F):
    """1-to-4 midpoint subdivision of ``V (n, 3)`` or frames ``(T, n, 3)``; children of face i are 4i..4i+3.

    Returns the new vertices (same leading axes), the new faces and the parent face of each child.
    """
    F = np.asarray(F)
    m = len(F)
    edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    keys, inverse = np.unique(edges, axis=0, return_inverse=True)
    mid = V.shape[-2] + inverse.reshape(3, m).T  # mid[i, k]: midpoint of edge k of face i
    Vs = np.concatenate([V, 0.5 * (V[..., keys[:, 0], :] + V[..., keys[:, 1], :])], axis=-2)
    a, b, c = F.T
    ab, bc, ca = mid.T
    children = np.stack(
        [np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1), np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)], axis=1
    )
    return Vs, children.reshape(-1, 3), np.repeat(np.arange(m), 4)


def grown(graph, labels, rings):
    """Every boundary pushed ``rings`` faces into the lower-numbered part (a connected, wrong start)."""
    L = np.asarray(labels).copy()
    p, q = graph.pairs[:, 0], graph.pairs[:, 1]
    for _ in range(rings):
        lp, lq = L[p].copy(), L[q].copy()
        L[p[lq > lp]] = lq[lq > lp]
        L[q[lp > lq]] = lp[lp > lq]
    return L


def turning(P, x0, degrees):
    """Frames of ``P`` with the points past ``x = x0`` turning about z by ``degrees`` (one per frame)."""
    out = np.repeat(P[None], len(degrees), axis=0)
    on = P[:, 0] > x0
    for t, a in enumerate(np.deg2rad(degrees)):
        R = np.array([[np.cos(a), np.sin(a), 0], [-np.sin(a), np.cos(a), 0], [0, 0, 1]])
        out[t, on] = (P[on] - [x0, 0.0, 0.0]) @ R + [x0, 0.0, 0.0]
    return out


def piecewise_rigid(anim, n_frames=6, seed=1):
    """Frames in which every vertex follows its part (``vertex_labels``) exactly rigidly."""
    import nearrigid

    rng = np.random.default_rng(seed)
    V0, F = anim.frames[0], anim.faces
    labels = anim.face_parts
    vp = nearrigid.vertex_labels(V0, F, labels)
    K = int(labels.max()) + 1
    R = np.array([[np.eye(3)] + [random_rotation(rng) for _ in range(n_frames - 1)] for _ in range(K)])
    t = rng.normal(scale=0.5, size=(K, n_frames, 3))
    t[:, 0] = 0
    X = np.einsum("vtab,vb->tva", R[vp], V0) + np.swapaxes(t[vp], 0, 1)
    return X, F, labels, vp


VALIDATE_JS = """
const fs = require("fs");
const validator = require("gltf-validator");
const data = new Uint8Array(fs.readFileSync(process.argv[process.argv.length - 1]));
validator.validateBytes(data, {maxIssues: 100}).then(
    (report) => console.log(JSON.stringify(report.issues)),
    (error) => { console.error(String(error)); process.exit(3); });
"""


def validate_glb(path: Path) -> dict:
    """The Khronos validator's ``issues`` for ``path`` (installed by scripts/_client_tools.sh)."""
    tools = Path(os.environ.get("NEARRIGID_NODE_TOOLS", ROOT / ".venv" / "node_tools"))
    assert (tools / "node_modules" / "gltf-validator").is_dir(), f"gltf-validator missing under {tools}: run scripts/_client_tools.sh"
    proc = subprocess.run(["node", "-e", VALIDATE_JS, str(path)], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "NODE_PATH": str(tools / "node_modules")})
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def run(capsys, *argv):
    """``nearrigid ARGV`` in this process: exit code, stdout, stderr."""
    from pipeline.cli import main

    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def one_error_line(err: str) -> str:
    """The one ``nearrigid: error: ...`` line of ``err`` (progress lines aside); fails otherwise."""
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(("reading", "smooth skin"))
             and " ..." not in ln and "nearrigid: read " not in ln]
    assert len(lines) == 1 and lines[0].startswith("nearrigid: error: "), err
    return lines[0]


# USD stages written directly with pxr (the cache readers' analytic cases).
SQUARE = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
CCW = np.array([[0, 1, 2], [0, 2, 3]])


def usd_stage(path, up="Y", meters=1.0, tcps=24.0, fps=24.0):
    """A new USD stage at ``path`` with its up axis, metres per unit and time code rates."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if up == "Z" else UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, meters)
    stage.SetTimeCodesPerSecond(tcps)
    stage.SetFramesPerSecond(fps)
    return stage


def usd_mesh(stage, prim_path, frames, counts, indices, codes=None, left=False):
    """A Mesh prim; ``frames (S, n, 3)`` at time codes ``codes`` (default 1..S), or one unsampled pose."""
    from pxr import UsdGeom, Vt

    mesh = UsdGeom.Mesh.Define(stage, prim_path)
    points = mesh.CreatePointsAttr()
    if codes is None and len(frames) == 1:
        points.Set(Vt.Vec3fArray.FromNumpy(np.asarray(frames[0], dtype=np.float32)))
    else:
        for code, X in zip(codes if codes is not None else range(1, len(frames) + 1), frames):
            points.Set(Vt.Vec3fArray.FromNumpy(np.asarray(X, dtype=np.float32)), float(code))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray(list(map(int, counts))))
    if isinstance(indices, list):  # one per time code: a topology change
        attr = mesh.CreateFaceVertexIndicesAttr()
        for code, idx in enumerate(indices, start=1):
            attr.Set(Vt.IntArray(np.asarray(idx).ravel().tolist()), float(code))
    else:
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(np.asarray(indices).ravel().tolist()))
    if left:
        mesh.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
    return mesh


def square_frames(T: int) -> np.ndarray:
    """``T`` frames of the unit square moving along +z."""
    return np.stack([SQUARE + [0.0, 0.0, 0.25 * t] for t in range(T)])


# The rig issue's checks of a written glTF (tests/test_rig.py, tests/test_export.py).
def bone_angles(glb) -> np.ndarray:
    """Degrees between every joint's local +Y (bind pose) and the direction to the mean of its
    children's joints, for the joints that have children."""
    bind = np.linalg.inv(glb.inverse_bind)
    out = []
    for k in range(len(glb.parents)):
        kids = np.flatnonzero(glb.parents == k)
        if kids.size == 0:
            continue
        d = bind[kids, :3, 3].mean(axis=0) - bind[k, :3, 3]
        y = bind[k, :3, 1]
        out.append(np.degrees(np.arccos(np.clip(d @ y / np.linalg.norm(d) / np.linalg.norm(y), -1, 1))))
    return np.array(out)


def check_posable(glb, min_pairs: int) -> None:
    """What the issue asks of a written file: fixed bone lengths, +Y along the bones, normals, names."""
    child = glb.parents >= 0
    rest_t = glb.rest_local[:, :3, 3]
    scale = np.abs(glb.positions).max()
    np.testing.assert_allclose(glb.translations[child], np.broadcast_to(rest_t[child][:, None], glb.translations[child].shape),
                               rtol=0, atol=1e-6 * scale)
    root = np.flatnonzero(~child)[0]
    assert np.ptp(glb.translations[root], axis=0).max() > 1e-3 * scale  # the root does move
    ang = bone_angles(glb)
    assert np.median(ang) < 5 and ang.max() < 20, ang
    assert glb.normals is not None and glb.normals.shape == glb.positions.shape
    np.testing.assert_allclose(np.linalg.norm(glb.normals, axis=1), 1.0, atol=1e-5)
    assert glb.colors is not None and glb.colors.shape[0] == len(glb.positions)
    names = glb.joint_names
    assert len(set(names)) == len(names)
    left = sum(nm.split(".")[1:2] == ["L"] for nm in names)
    right = sum(nm.split(".")[1:2] == ["R"] for nm in names)
    assert left == right >= min_pairs, names


# Mesh files as bytes (the readers' byte-level tests: test_input_bytes, test_reader_fuzz).

def ply_bytes(V, F, fmt: str, real: str = "float") -> bytes:
    """A PLY file of ``V, F``: ``fmt`` ascii or binary_little/big_endian, coordinates as ``real`` (float, double)."""
    head = (f"ply\nformat {fmt} 1.0\ncomment made by the tests\nelement vertex {len(V)}\n"
            + "".join(f"property {real} {axis}\n" for axis in "xyz")
            + f"element face {len(F)}\nproperty list uchar int vertex_indices\nend_header\n").encode()
    if fmt == "ascii":
        return head + "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in V.tolist()).encode() + \
            "".join(f"3 {a} {b} {c}\n" for a, b, c in F.tolist()).encode()
    e = "<" if fmt == "binary_little_endian" else ">"
    rec = np.zeros(len(F), dtype=[("n", "u1"), ("i", e + "i4", (3,))])
    rec["n"], rec["i"] = 3, F
    return head + V.astype(e + ("f4" if real == "float" else "f8")).tobytes() + rec.tobytes()


def off_bytes(V, F) -> bytes:
    """An OFF file of ``V, F`` (one comment line)."""
    return (f"OFF\n# made by the tests\n{len(V)} {len(F)} 0\n" + "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in V.tolist())
            + "".join(f"3 {a} {b} {c}\n" for a, b, c in F.tolist())).encode()


def stl_ascii_bytes(V, F) -> bytes:
    """An ASCII STL of ``V, F``: each facet's seven statements."""
    out = ["solid test"]
    for tri in V[F].tolist():
        out += ["facet normal 0 0 1", " outer loop"] + [f"  vertex {x!r} {y!r} {z!r}" for x, y, z in tri]
        out += [" endloop", "endfacet"]
    return ("\n".join(out + ["endsolid test"]) + "\n").encode()


def stl_binary_bytes(V, F) -> bytes:
    """A binary STL of ``V, F`` whose 80-byte header starts with 'solid', as many exporters write it."""
    rec = np.zeros(len(F), dtype=[("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")])
    rec["corners"] = V[F]
    return b"solid made by the tests (binary)".ljust(80, b" ") + struct.pack("<I", len(F)) + rec.tobytes()
