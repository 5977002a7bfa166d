"""GLB packer and reader (pipeline.io.gltf), checked by the Khronos glTF validator."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

import nearrigid
from nearrigid.rig.rig import part_rig
from nearrigid.rig.skeleton import Skeleton, part_skeleton
from nearrigid.rig.skinning import Skin, rigid_skin, skinning_error, smooth_skin
from pipeline.errors import InputError
from pipeline.io.gltf import read_glb, skin_motions, write_glb
from helpers import piecewise_rigid, validate_glb as validate

ROOT = Path(__file__).resolve().parents[1]



def export_arrays(X, F, labels, vp, skin: str, path: Path, fps: float = 30.0):
    sk = part_skeleton(X[0], F, labels)
    R, t = nearrigid.fit_rigid_motions(X, vp)
    fit = rigid_skin(vp, R, t) if skin == "rigid" else smooth_skin(X, vp, sk.adjacency, R, t, iterations=3)
    write_glb(path, X[0], F, part_rig(sk, fit), fps)
    return sk, fit


def written_error(path: Path, X, vp) -> float:
    glb = read_glb(path)
    R, t = skin_motions(glb)
    return skinning_error(X, glb.joints, glb.weights.astype(float), R, t, rest=glb.positions.astype(float),
                          used=vp >= 0)


@pytest.mark.parametrize("skin", ["rigid", "smooth"])
def test_piecewise_rigid_animation_round_trips_at_float32_precision_and_validates(quadruped, tmp_path, skin):
    X, F, labels, vp = piecewise_rigid(quadruped, n_frames=7)
    path = tmp_path / f"{skin}.glb"
    sk, fit = export_arrays(X, F, labels, vp, skin, path, fps=24)
    err = written_error(path, X, vp)
    # float32 positions, quaternions and translations: ~1e-5 in 1000 x RMS / diagonal units
    # (RMS ~1e-8 of the diagonal); the rigid skin of these frames is exact in float64.
    assert err < 5e-5, err
    glb = read_glb(path)
    K = int(labels.max()) + 1
    assert glb.joint_names == [f"part_{k:02d}" for k in range(K)]
    np.testing.assert_array_equal(glb.parents, sk.parents)
    np.testing.assert_array_equal(glb.faces, F)
    np.testing.assert_allclose(glb.positions, X[0], rtol=0, atol=1e-6 * np.abs(X[0]).max())
    np.testing.assert_allclose(glb.times, np.arange(len(X)) / 24, rtol=1e-6)
    assert glb.interpolation == {"LINEAR"} and glb.fps == 24
    np.testing.assert_allclose(glb.weights.sum(axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(glb.inverse_bind[:, :3, 3], -sk.joints, atol=1e-6)
    issues = validate(path)
    assert issues["numErrors"] == 0, issues["messages"]
    assert issues["numWarnings"] == 0, issues["messages"]


def test_validator_catches_a_broken_file(quadruped, tmp_path):
    """The check above can fail: weights that do not sum to one are an error."""
    X, F, labels, vp = piecewise_rigid(quadruped, n_frames=3)
    sk = part_skeleton(X[0], F, labels)
    R, t = nearrigid.fit_rigid_motions(X, vp)
    bad = tmp_path / "bad.glb"
    from pipeline.io import gltf

    data = bytearray(gltf.glb_bytes(X[0], F, part_rig(sk, rigid_skin(vp, R, t)), 30))
    doc_len = int.from_bytes(data[12:16], "little")
    doc = json.loads(data[20:20 + doc_len])
    weights = doc["meshes"][0]["primitives"][0]["attributes"]["WEIGHTS_0"]
    view = doc["bufferViews"][doc["accessors"][weights]["bufferView"]]
    start = 20 + doc_len + 8 + view["byteOffset"]
    w = np.frombuffer(bytes(data[start:start + view["byteLength"]]), dtype="<f4").copy()
    w[::4] = 0.5
    data[start:start + view["byteLength"]] = w.tobytes()
    bad.write_bytes(bytes(data))
    issues = validate(bad)
    assert issues["numErrors"] > 0
    assert any("WEIGHTS" in m.get("code", "") or "weight" in m.get("message", "").lower() for m in issues["messages"])


def test_more_than_256_joints_and_65536_vertices_use_wider_indices(tmp_path):
    n = 70_000
    rng = np.random.default_rng(0)
    V = rng.normal(size=(n, 3))
    F = np.stack([np.arange(n - 2), np.arange(1, n - 1), np.arange(2, n)], axis=1)
    K, T = 300, 2
    parents = np.concatenate([[-1], np.zeros(K - 1, dtype=np.int64)])
    joints_at = rng.normal(size=(K, 3))
    J = (np.arange(n) % K)[:, None]
    skeleton = Skeleton(parents=parents, joints=joints_at, order=np.arange(K), root=0,
                        adjacency=np.zeros((K, K), dtype=bool))
    still = Skin(joints=J, weights=np.ones((n, 1)), R=np.broadcast_to(np.eye(3), (K, T, 3, 3)), t=np.zeros((K, T, 3)))
    path = write_glb(tmp_path / "wide.glb", V, F, part_rig(skeleton, still), 30)
    glb = read_glb(path)
    np.testing.assert_array_equal(glb.faces, F)
    np.testing.assert_array_equal(glb.joints[:, 0], J[:, 0])
    R, t = skin_motions(glb)
    np.testing.assert_allclose(R, np.broadcast_to(np.eye(3), R.shape), atol=1e-6)
    np.testing.assert_allclose(t, 0, atol=1e-5)
    assert validate(path)["numErrors"] == 0


def test_read_glb_refuses_other_files(tmp_path):
    p = tmp_path / "x.glb"
    p.write_bytes(b"not a glb at all, just text")
    with pytest.raises(InputError, match="not a glTF 2.0"):
        read_glb(p)


def test_one_part_and_an_unreferenced_vertex(two_bone, tmp_path):
    """K = 1 (a one-joint skeleton) and a vertex in no face (bound to the root, not measured)."""
    X = np.concatenate([two_bone.frames, two_bone.frames[:, :1] + 5.0], axis=1)
    F = two_bone.faces
    labels = np.zeros(len(F), dtype=np.int64)
    vp = nearrigid.vertex_labels(X[0], F, labels)
    assert vp[-1] == -1
    for skin in ("rigid", "smooth"):
        path = tmp_path / f"{skin}.glb"
        sk, fit = export_arrays(X, F, labels, vp, skin, path)
        assert sk.parents.tolist() == [-1] and fit.joints[-1, 0] == 0
        R, t = nearrigid.fit_rigid_motions(X, vp)
        expected = nearrigid.rigidity.piecewise_rigid_error(X, vp, 1).overall
        assert written_error(path, X, vp) == pytest.approx(expected, rel=1e-4)
        assert validate(path)["numErrors"] == 0
