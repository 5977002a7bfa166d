"""``nearrigid export -o F.usd|.usda|.usdc|.fbx``: UsdSkel played by OpenUSD, FBX played by Blender."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from nearrigid.rig.rig import Clip, Rig, keys_from_motions, part_rig, skinning_motions
from nearrigid.rig.skeleton import part_skeleton
from nearrigid.rig.skinning import rigid_skin
from nearrigid.rigidity import fit_rigid_motions, vertex_labels
from pipeline.io.usd_rig import write_usd_rig
from pipeline.qa.blender_play import aligned_error, blender_playback, rest_alignment
from helpers import one_error_line, run


def usdskel_frames(path):
    """OpenUSD's own skinning of ``path`` (``UsdSkel.BakeSkinning`` over the stage, on a copy of its layer)."""
    from pxr import Sdf, Usd, UsdGeom, UsdSkel

    layer = Sdf.Layer.CreateAnonymous(".usda")
    layer.TransferContent(Sdf.Layer.FindOrOpen(str(path)))
    stage = Usd.Stage.Open(layer)
    assert UsdSkel.BakeSkinning(stage.Traverse())
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Rig/Mesh"))
    times = mesh.GetPointsAttr().GetTimeSamples()
    return np.array(times), np.array([np.array(mesh.GetPointsAttr().Get(t), dtype=np.float64) for t in times])


def validation_errors(path) -> list:
    """Every registered UsdValidation validator on the written stage: what they report."""
    from pxr import Usd, UsdValidation

    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    assert len(validators) >= 20  # usdSkel, usdGeom, usdShade, usdUtils, ... validators
    errors = UsdValidation.ValidationContext(validators).Validate(Usd.Stage.Open(str(path)))
    return [e.GetErrorAsString() for e in errors]


def error_of(frames, X, used) -> float:
    diag = float(np.linalg.norm(X[0].max(0) - X[0].min(0)))
    return 1000 * float(np.sqrt(((frames - X)[:, used] ** 2).sum() / (3 * used.sum() * len(X)))) / diag


def lbs(rig: Rig, rest) -> np.ndarray:
    """``(T, n, 3)``: what the rig's skin does to ``rest`` (linear blend of ``G_t bind^-1``)."""
    R, t = skinning_motions(rig)
    J, W = rig.skin_joints, rig.skin_weights
    moved = np.einsum("vjtab,vb->vjta", R[J], rest) + t[J]
    return np.einsum("vj,vjta->tva", W, moved)


@pytest.mark.parametrize("skin,suffix", [("rigid", ".usd"), ("smooth", ".usda"), ("rigid", ".usdc")])
def test_usd_export_plays_in_usdskel_as_its_report_says(segmented, tmp_path, capsys, skin, suffix):
    from pxr import Usd, UsdGeom, UsdSkel

    anim, npz, out = segmented
    dest = tmp_path / f"horse{suffix}"
    code, stdout, err = run(capsys, "export", out, "-o", dest, "--skin", skin, "--fps", 24)
    assert code == 0, err
    rep = json.loads((tmp_path / f"horse{suffix}.export.json").read_text())
    seg = json.loads((out / "report.json").read_text())
    X, T = anim.frames, len(anim.frames)
    used = np.load(out / "rigid.npz")["vertex_part"] >= 0
    times, played = usdskel_frames(dest)
    np.testing.assert_array_equal(times, np.arange(T))  # one sample per frame
    err_usd = error_of(played, X, used)
    assert rep["format"] == "usd" and rep["keyframes"] == T and rep["skin"] == skin
    assert err_usd <= 1.02 * rep["error"] and rep["error"] <= 1.02 * err_usd
    if skin == "rigid":
        assert err_usd <= 1.02 * seg["rigidity_error"] and rep["max_influences"] == 1
    else:
        assert err_usd < 0.8 * seg["rigidity_error"] and 1 < rep["max_influences"] <= 4
    assert validation_errors(dest) == []
    stage = Usd.Stage.Open(str(dest))
    assert stage.GetTimeCodesPerSecond() == 24 and (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, T - 1)
    assert UsdGeom.GetStageUpAxis(stage) == "Y" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Rig/Mesh"))
    labels = np.load(out / "labels.npy")
    np.testing.assert_array_equal(np.array(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("part").Get()), labels)
    subsets = UsdGeom.Subset.GetGeomSubsets(mesh, "face", "part")
    assert len(subsets) == seg["n_parts"] and UsdGeom.Subset.ValidateFamily(mesh, "face", "part")[0]
    for s in subsets:  # each subset is its part's faces
        np.testing.assert_array_equal(np.array(s.GetIndicesAttr().Get()), np.flatnonzero(labels == int(s.GetPrim().GetName()[5:])))
    binding = UsdSkel.BindingAPI(mesh)
    assert binding.GetJointIndicesPrimvar().GetElementSize() == binding.GetJointWeightsPrimvar().GetElementSize()
    np.testing.assert_array_equal(np.array(binding.GetGeomBindTransformAttr().Get()), np.eye(4))
    assert binding.GetSkeletonRel().GetTargets() == ["/Rig/Skeleton"]
    assert len(mesh.GetNormalsAttr().Get()) == anim.frames.shape[1]
    assert "error of the written animation" in stdout


def rotated_rig(anim, seed: int = 3) -> tuple:
    """A rig with rotated bind frames, dotted names (two that collide once made USD identifiers),
    joints listed children first, and two clips: the writer must not rely on today's rig."""
    X, F, L = anim.frames, anim.faces, anim.face_parts
    vp = vertex_labels(X[0], F, L)
    R, t = fit_rigid_motions(X, vp)
    skel = part_skeleton(X[0], F, L)
    base = part_rig(skel, rigid_skin(vp, R, t, fallback=skel.root))
    K = base.n_joints
    from scipy.spatial.transform import Rotation

    bind = base.bind.copy()
    bind[:, :3, :3] = Rotation.random(K, random_state=seed).as_matrix()
    perm = np.argsort(-np.asarray(joint_depths(base.parents)), kind="stable")  # deepest joints first
    slot = np.empty(K, dtype=np.int64)
    slot[perm] = np.arange(K)
    parents = np.where(base.parents[perm] >= 0, slot[np.maximum(base.parents[perm], 0)], -1)
    names = [f"{n}.L.2" for n in anim.part_names]
    a, b = next(np.flatnonzero(base.parents == q)[:2] for q in range(K) if (base.parents == q).sum() >= 2)
    names[a], names[b] = "leg.front.L", "leg_front_L"  # siblings: one USD identifier
    rotations, translations = keys_from_motions(parents, bind[perm], R[perm], t[perm])
    rig = Rig(names=tuple(names[i] for i in perm), parents=parents, bind=bind[perm], rotations=rotations,
              translations=translations, skin_joints=slot[base.skin_joints], skin_weights=base.skin_weights,
              clips=(Clip("walk", 0, 5), Clip("trot", 5, len(X))))
    return rig, vp


def joint_depths(parents):
    depth = np.zeros(len(parents), dtype=np.int64)
    for k in range(len(parents)):
        p = parents[k]
        while p >= 0:
            depth[k] += 1
            p = parents[p]
    return depth


@pytest.fixture(scope="module")
def rotated(tmp_path_factory):
    from nearrigid.testing.synthetic import articulated_animation

    anim = articulated_animation("quadruped", n_frames=8, blend=0.0)
    rig, vp = rotated_rig(anim)
    path = write_usd_rig(tmp_path_factory.mktemp("usd") / "rotated.usda", anim.frames[0], anim.faces,
                         anim.face_parts, rig, 25.0)
    return anim, rig, vp, path


def test_usd_writer_takes_any_rig_record(rotated):
    from pxr import Usd, UsdSkel

    anim, rig, vp, path = rotated
    X = anim.frames
    assert not np.allclose(rig.bind[:, :3, :3], np.eye(3))
    np.testing.assert_allclose(lbs(rig, X[0]), X, atol=1e-9)  # the rig reproduces the parts' motions ...
    times, played = usdskel_frames(path)
    np.testing.assert_array_equal(times, np.arange(len(X)))
    diag = float(np.linalg.norm(X[0].max(0) - X[0].min(0)))
    np.testing.assert_allclose(played, X, atol=2e-6 * diag)  # ... and so does OpenUSD, to float32
    assert validation_errors(path) == []
    stage = Usd.Stage.Open(str(path))
    skel = UsdSkel.Skeleton(stage.GetPrimAtPath("/Rig/Skeleton"))
    joints, names = list(skel.GetJointsAttr().Get()), list(skel.GetJointNamesAttr().Get())
    assert sorted(names) == sorted(rig.names) and len(set(joints)) == len(joints)
    assert {j.split("/")[-1] for j in joints} >= {"leg_front_L", "leg_front_L_2"}
    for j, name in zip(joints, names):  # parents before children, paths from the rig's parents
        k = rig.names.index(name)
        p = rig.parents[k]
        assert j.count("/") == int(joint_depths(rig.parents)[k])
        if p >= 0:
            assert j.rsplit("/", 1)[0] == joints[names.index(rig.names[p])]
    query = UsdSkel.Cache().GetSkelQuery(skel)
    bind = np.array(query.GetJointWorldBindTransforms())
    order = [rig.names.index(n) for n in names]
    np.testing.assert_allclose(bind.transpose(0, 2, 1), rig.bind[order], atol=1e-12)
    for name, (lo, hi) in {"walk": (0, 5), "trot": (5, len(X))}.items():
        clip = UsdSkel.Animation(stage.GetPrimAtPath(f"/Rig/Clips/{name}"))
        assert list(clip.GetRotationsAttr().GetTimeSamples()) == list(range(hi - lo))
        assert clip.GetPrim().GetCustomDataByKey("nearrigid:clip")["start"] == lo


def test_missing_usd_core_or_blender_is_one_line(segmented, tmp_path, capsys, monkeypatch):
    anim, npz, out = segmented
    monkeypatch.setitem(sys.modules, "pxr", None)  # `import pxr` fails
    code, _, err = run(capsys, "export", out, "-o", tmp_path / "a.usd")
    assert code == 2 and "pip install 'nearrigid[usd]'" in one_error_line(err)
    code, _, err = run(capsys, "segment", npz, "-o", tmp_path / "seg", "--export", "usd")
    assert code == 2 and "pip install 'nearrigid[usd]'" in one_error_line(err)
    monkeypatch.setenv("NEARRIGID_BLENDER_PYTHON", str(tmp_path / "no-blender" / "python"))
    code, _, err = run(capsys, "export", out, "-o", tmp_path / "a.fbx")
    assert code == 2 and "NEARRIGID_BLENDER_PYTHON" in one_error_line(err) and "nearrigid[blender]" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------ Blender


@pytest.mark.parametrize("skin", ["rigid", "smooth"])
def test_blender_plays_the_fbx_and_the_usd_as_reported(segmented, tmp_path, capsys, skin):
    anim, npz, out = segmented
    X = anim.frames
    used = np.load(out / "rigid.npz")["vertex_part"] >= 0
    rigidity = json.loads((out / "report.json").read_text())["rigidity_error"]
    for name in ("a.fbx", "a.usdc"):
        code, _, err = run(capsys, "export", out, "-o", tmp_path / name, "--skin", skin, "--fps", 24, "-q")
        assert code == 0, err
        rep = json.loads((tmp_path / f"{name}.export.json").read_text())
        played = blender_playback(tmp_path / name, 24, tmp_path)
        assert played["frames"].shape == X.shape and set(played["keyframes"].tolist()) == {len(X)}
        # FBX and USD say +Y up; Blender turns that into its +Z up: (x, y, z) -> (x, -z, y).
        np.testing.assert_allclose(rest_alignment(played["rest"], X[0]), [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-6)
        err = aligned_error(played["rest"], played["frames"], X, used)
        assert err <= 1.02 * rep["error"] and rep["error"] <= 1.02 * err, (name, err, rep["error"])
        assert (err <= 1.02 * rigidity) if skin == "rigid" else (err < 0.8 * rigidity)


def test_blender_plays_a_usd_and_an_fbx_rig_with_rotated_binds(rotated, tmp_path):
    from pipeline.io.fbx import write_fbx

    anim, rig, vp, path = rotated
    fbx = write_fbx(tmp_path / "rotated.fbx", anim.frames[0], anim.faces, rig, 25.0)
    for played in (blender_playback(path, 25, tmp_path), blender_playback(fbx, 25, tmp_path)):
        assert played["frames"].shape == anim.frames.shape
        assert set(played["keyframes"].tolist()) == {len(anim.frames)}
        err = aligned_error(played["rest"], played["frames"], anim.frames)
        assert err < 1e-3, err  # exact parts: what Blender's importers play is the animation


def test_segment_and_batch_export_usd_and_fbx(segmented, tmp_path, capsys):
    anim, npz, _ = segmented
    out = tmp_path / "seg"
    code, stdout, err = run(capsys, "segment", npz, "-o", out, "--export", "usd", "--fps", 12)
    assert code == 0, err
    rep = json.loads((out / "report.json").read_text())
    assert {"animation.usd", "animation.usd.export.json"} <= set(rep["outputs"]["files"])
    exp = json.loads((out / "animation.usd.export.json").read_text())
    assert exp["format"] == "usd" and exp["file"] == str(out.resolve() / "animation.usd") and "animation.usd" in stdout
    times, played = usdskel_frames(out / "animation.usd")
    assert len(times) == len(anim.frames)
    assert error_of(played, anim.frames, np.load(out / "rigid.npz")["vertex_part"] >= 0) <= 1.02 * exp["error"]
    src = tmp_path / "in"
    src.mkdir()
    (src / "quad.npz").write_bytes(npz.read_bytes())
    for fmt in ("usd", "fbx"):
        root = tmp_path / f"batch-{fmt}"
        code, _, err = run(capsys, "batch", src, "-o", root, "--jobs", "0", "--export", fmt, "-q")
        assert code == 0, err
        exp = json.loads((root / "quad" / f"animation.{fmt}.export.json").read_text())
        assert exp["format"] == fmt and (root / "quad" / f"animation.{fmt}").is_file()
        assert exp["keyframes"] == len(anim.frames) and exp["error"] <= 1.02 * rep["rigidity_error"]
    assert not [p for p in tmp_path.rglob("*.tmp-*")]


@pytest.mark.slow
def test_horse_usd_and_fbx_play_at_the_labels_error(shared_data, tmp_path, capsys):
    from pipeline.io.readers import read_animation

    horse = shared_data / "horse-gallop"
    out = tmp_path / "horse"
    assert run(capsys, "segment", horse, "-o", out, "-q")[0] == 0
    X = read_animation(horse).frames
    rigidity = json.loads((out / "report.json").read_text())["rigidity_error"]
    used = np.load(out / "rigid.npz")["vertex_part"] >= 0
    assert run(capsys, "export", out, "-o", tmp_path / "horse.usd", "--fps", 25, "-q")[0] == 0
    times, played = usdskel_frames(tmp_path / "horse.usd")
    stated = json.loads((tmp_path / "horse.usd.export.json").read_text())
    # The played file is the error its report states; the rotation-only joints cost a little
    # against the free parts (issue 23 allows 1.25x; measured 1.056x on the horse).
    assert len(times) == len(X) and error_of(played, X, used) <= 1.02 * stated["error"]
    assert stated["error"] <= 1.25 * rigidity
    assert validation_errors(tmp_path / "horse.usd") == []
    assert run(capsys, "export", out, "-o", tmp_path / "horse.fbx", "--fps", 25, "-q")[0] == 0
    played = blender_playback(tmp_path / "horse.fbx", 25, tmp_path)
    assert set(played["keyframes"].tolist()) == {len(X)}
    assert aligned_error(played["rest"], played["frames"], X, used) <= 1.02 * stated["error"]
