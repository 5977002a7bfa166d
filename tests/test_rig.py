"""A rig a TD can pose: pivots, rotation-only joints, bones along the limbs, hierarchy, names."""

from __future__ import annotations

import json

import numpy as np
import pytest

import nearrigid
from nearrigid.rig.fit_rig import fit_rig
from nearrigid.rig.joint_names import joint_names, mirror_plane
from nearrigid.rig.rotation_joints import rotation_joints
from nearrigid.rig.skeleton import part_skeleton
from nearrigid.rig.skinning import rigid_skin, skinning_error
from nearrigid.testing.synthetic import articulated_animation
from pipeline.cli import main
from pipeline.io.gltf import read_glb, skin_motions
from pipeline.io.writers import write_animation
from helpers import bone_angles, check_posable  # noqa: F401


# ------------------------------------------------------------------------------ analytic


def test_a_chain_with_known_pivots_recovers_them_within_one_percent_of_a_bone():
    anim = articulated_animation("chain", n_frames=12, n_bones=5, target_faces=3000, seed=3)
    X, F, vp = anim.frames, anim.faces, anim.vertex_parts
    R, t = nearrigid.fit_rigid_motions(X, vp)
    sk = part_skeleton(X[0], F, anim.face_parts)
    Rc, tc, tree = rotation_joints(X, vp, sk.parents, R, t, sk.joints)
    bone = 0.8
    for k in np.flatnonzero(sk.parents >= 0):
        p = sk.parents[k]
        truth = anim.part_joints[max(k, p)]  # the joint between bars k and p is the later bar's
        assert np.linalg.norm(tree.pivots[k] - truth) < 0.01 * bone, (k, tree.pivots[k], truth)
    # The chain is exactly rotation-only: the constrained rigid skin is as exact as the free one.
    rs = rigid_skin(vp, Rc, tc)
    assert skinning_error(X, rs.joints, rs.weights, Rc, tc) < 1e-3
    # ... and every non-root joint's world pivot follows its parent's motion.
    for k in np.flatnonzero(sk.parents >= 0):
        p = sk.parents[k]
        a = np.einsum("tab,b->ta", Rc[k], tree.pivots[k]) + tc[k]
        b = np.einsum("tab,b->ta", Rc[p], tree.pivots[k]) + tc[p]
        np.testing.assert_allclose(a, b, atol=1e-9)


def test_rotation_only_fit_is_close_to_the_free_fit_on_a_blended_creature():
    quadruped = articulated_animation("quadruped", n_frames=12, blend=0.1)
    X, F, vp = quadruped.frames, quadruped.faces, quadruped.vertex_parts
    R, t = nearrigid.fit_rigid_motions(X, vp)
    free = skinning_error(X, vp[:, None], np.ones((len(vp), 1)), R, t)
    fit = fit_rig(X, F, quadruped.face_parts, vp, R, t)
    assert fit.free_error == pytest.approx(free, rel=1e-9)
    assert free <= fit.rigid_error <= 1.25 * free


def test_mirrored_creature_gets_left_and_right_on_the_right_parts(quadruped):
    V, vp = quadruped.frames[0], quadruped.vertex_parts
    plane = mirror_plane(V)
    assert plane is not None and abs(plane.normal[1]) > 0.999  # the model's y = 0 plane
    sk = part_skeleton(V, quadruped.faces, quadruped.face_parts)
    names = joint_names(V, vp, sk.parents, sk.joints)
    truth = dict(zip(quadruped.part_names, names))
    for tag, suffix in (("fl", ".L."), ("bl", ".L."), ("fr", ".R."), ("br", ".R.")):  # +y is .L
        for seg in ("upper", "lower"):
            assert suffix in truth[f"leg_{tag}_{seg}"], truth
    assert truth["leg_fl_upper"].replace(".L.", ".R.") == truth["leg_fr_upper"]
    assert truth["leg_bl_lower"].replace(".L.", ".R.") == truth["leg_br_lower"]
    assert truth["torso"] == "root" and not any(s in truth[k] for k in ("neck", "head", "tail_tip") for s in (".L", ".R"))
    assert names == joint_names(V.copy(), vp, sk.parents, sk.joints)  # the same names again


def test_a_lopsided_pose_has_no_mirror_plane(quadruped):
    rng = np.random.default_rng(0)
    V = quadruped.frames[0] * rng.uniform(0.5, 1.5, size=3) + rng.normal(scale=0.2, size=quadruped.frames[0].shape)
    assert mirror_plane(V) is None
    sk = part_skeleton(V, quadruped.faces, quadruped.face_parts)
    names = joint_names(V, quadruped.vertex_parts, sk.parents, sk.joints)
    assert len(set(names)) == len(names) and not any(".L" in n or ".R" in n for n in names)


def test_a_biped_chains_its_torso_into_a_spine():
    anim = articulated_animation("biped", n_frames=4, target_faces=4000)
    names = anim.part_names
    sk = part_skeleton(anim.frames[0], anim.faces, anim.face_parts)
    assert names[sk.root] in ("pelvis", "abdomen", "chest")
    assert np.bincount(sk.parents[sk.parents >= 0]).max() <= 4
    parent = {names[k]: (None if p < 0 else names[p]) for k, p in enumerate(sk.parents)}
    # pelvis - abdomen - chest is a chain, limbs hang from the patch they are cut from.
    assert {parent["pelvis"], parent["chest"]} <= {"abdomen", None} or parent["abdomen"] in ("pelvis", "chest")
    assert parent["upper_arm_l"] == parent["upper_arm_r"] == "chest"
    assert parent["thigh_l"] == parent["thigh_r"] == "pelvis"
    assert parent["foot_l"] == "shin_l" and parent["forearm_r"] == "upper_arm_r"


# ------------------------------------------------------------------------------ the file


@pytest.fixture(scope="module")
def quadruped_result(tmp_path_factory):
    anim = articulated_animation("quadruped", n_frames=10, blend=0.1, target_faces=3000)
    base = tmp_path_factory.mktemp("rig")
    npz = write_animation(base / "quadruped.npz", anim.frames, anim.faces, fmt="npz")[0]
    out = base / "seg"
    assert main(["segment", str(npz), "-o", str(out), "-q", "--parts", "13"]) == 0
    return anim, out


@pytest.mark.parametrize("skin", ["rigid", "smooth"])
def test_exported_rig_is_posable(quadruped_result, tmp_path, skin):
    anim, out = quadruped_result
    dest = tmp_path / f"{skin}.glb"
    assert main(["export", str(out), "-o", str(dest), "--skin", skin, "-q"]) == 0
    glb = read_glb(dest)
    check_posable(glb, min_pairs=4)
    rep = json.loads((tmp_path / f"{skin}.glb.export.json").read_text())
    assert rep["joint_names"] == glb.joint_names and rep["max_children"] == 6  # torso: 4 legs, neck, tail
    R, t = skin_motions(glb)
    err = skinning_error(anim.frames, glb.joints, glb.weights.astype(float), R, t, rest=glb.positions.astype(float))
    assert err == pytest.approx(rep["error"], rel=1e-6)


def test_joint_names_file_renames_and_bad_files_are_one_line_errors(quadruped_result, tmp_path, capsys):
    _, out = quadruped_result
    dest = tmp_path / "a.glb"
    assert main(["export", str(out), "-o", str(dest), "-q"]) == 0
    default = read_glb(dest).joint_names
    good = tmp_path / "names.json"
    good.write_text(json.dumps({"0": "first", default[1]: "second"}))
    assert main(["export", str(out), "-o", str(dest), "-q", "--joint-names", str(good)]) == 0
    assert read_glb(dest).joint_names == ["first", "second"] + default[2:]
    capsys.readouterr()
    for text, needle in (("{not json", "not a JSON"), ('["a"]', "expected a JSON object"),
                         ('{"no such joint": "x"}', "names no joint"), ('{"0": "x", "1": "x"}', "two joints"),
                         ('{"0": 3}', "expected a JSON object")):
        bad = tmp_path / "bad.json"
        bad.write_text(text)
        assert main(["export", str(out), "-o", str(tmp_path / "b.glb"), "--joint-names", str(bad)]) == 2
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("nearrigid: error")]
        assert len(err) == 1 and str(bad) in err[0] and needle in err[0], err
        assert not (tmp_path / "b.glb").exists()
    assert main(["export", str(out), "-o", str(tmp_path / "b.glb"), "--joint-names", str(tmp_path / "none.json")]) == 2
