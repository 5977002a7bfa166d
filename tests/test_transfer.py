"""Deformation transfer and the variant-pose correction (nearrigid.transfer, nearrigid.transfer.correspondence).

Ground truth comes from a test-local articulated tube chain rather than ``nearrigid.testing.synthetic``:
the check needs a target with *the same connectivity* but different bone lengths and radii, posed
by forward kinematics about known joints, which the voxel shapes there cannot give (their
connectivity changes with the proportions and their joints are private).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nearrigid import InputError
from nearrigid.transfer.correspondence import identity_correspondence, marker_correspondence, read_markers_text
from nearrigid.transfer.transfer import DeformationTransfer, carry_labels, part_rotations, rigid_motions, transfer

AXES = ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))
SRC_LENGTHS, SRC_RADII = (1.0, 0.8, 0.7, 0.5), (0.2, 0.15, 0.12, 0.1)
TGT_LENGTHS, TGT_RADII = (0.7, 1.1, 0.9, 0.4), (0.25, 0.12, 0.15, 0.08)
REST_BEND = np.deg2rad([0.0, 50.0, -40.0, 35.0])


def rotation(axis, theta):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def tube_chain(lengths, radii, n_around=12, rings_per_bone=6):
    """Closed tube along +x made of bones; returns V, F (outward), vertex bone, joint x positions."""
    nb = len(lengths)
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    r = np.arange(nb * rings_per_bone + 1)
    bone = np.minimum(r // rings_per_bone, nb - 1)
    x = starts[bone] + (r - bone * rings_per_bone) / rings_per_bone * np.asarray(lengths)[bone]
    rad = np.asarray(radii)[bone]
    a = 2 * np.pi * np.arange(n_around) / n_around
    ring = np.stack([np.repeat(x[:, None], n_around, 1), rad[:, None] * np.cos(a), rad[:, None] * np.sin(a)], axis=2)
    V = np.concatenate([ring.reshape(-1, 3), [[x[0] - 0.5 * rad[0], 0, 0], [x[-1] + 0.5 * rad[-1], 0, 0]]])
    vbone = np.concatenate([np.repeat(bone, n_around), [0, nb - 1]])
    nr = len(x)
    i = np.arange(nr - 1)[:, None] * n_around
    j = np.arange(n_around)[None, :]
    a0, a1 = i + j, i + (j + 1) % n_around
    b0, b1 = a0 + n_around, a1 + n_around
    F = [np.stack([a0, b0, b1], -1).reshape(-1, 3), np.stack([a0, b1, a1], -1).reshape(-1, 3)]
    jj = np.arange(n_around)
    last = (nr - 1) * n_around
    F.append(np.stack([np.full(n_around, nr * n_around), (jj + 1) % n_around, jj], -1))
    F.append(np.stack([np.full(n_around, nr * n_around + 1), last + jj, last + (jj + 1) % n_around], -1))
    return V, np.concatenate(F).astype(np.int64), vbone, starts


def pose(V, vbone, starts, angles, root_R=np.eye(3), root_t=np.zeros(3)):
    """Forward kinematics: bone b turns by angles[b] about AXES[b] at its joint, rigid skinning."""
    transforms = [(root_R, np.asarray(root_t, float))]
    for b in range(1, len(starts)):
        Rp, tp = transforms[-1]
        joint = np.array([starts[b], 0.0, 0.0])
        Rb = Rp @ rotation(AXES[b], angles[b])
        transforms.append((Rb, Rp @ joint + tp - Rb @ joint))
    X = np.empty_like(V)
    for b, (R, t) in enumerate(transforms):
        m = vbone == b
        X[m] = V[m] @ R.T + t
    return X


def face_bones(F, vbone):
    s = np.sort(vbone[F], axis=1)
    return np.where(s[:, 0] == s[:, 1], s[:, 0], s[:, 1])


@pytest.fixture(scope="module")
def scene():
    """Source animation, target with other proportions in a bent rest pose, and the target's truth."""
    rng = np.random.default_rng(3)
    T = 8
    angles = np.deg2rad(60.0) * rng.uniform(-1, 1, (T, 4))
    angles[0] = 0.0
    angles[:, 0] = 0.0
    axis = rng.normal(size=3)
    roots = [(rotation(axis, 0.4 * t / T), np.array([0.1 * t, -0.05 * t, 0.02 * t])) for t in range(T)]
    Vs, F, vbone, s_starts = tube_chain(SRC_LENGTHS, SRC_RADII)
    Vt, Ft, vbone_t, t_starts = tube_chain(TGT_LENGTHS, TGT_RADII)
    np.testing.assert_array_equal(F, Ft)
    src = np.stack([pose(Vs, vbone, s_starts, angles[t], *roots[t]) for t in range(T)])
    target_rest = pose(Vt, vbone, t_starts, REST_BEND)
    truth = np.stack([pose(Vt, vbone, t_starts, angles[t], *roots[t]) for t in range(T)])
    diag = float(np.linalg.norm(np.ptp(target_rest, axis=0)))
    return dict(src=src, F=F, labels=face_bones(F, vbone), target_rest=target_rest, target_straight=Vt,
                truth=truth, diag=diag, vbone=vbone, t_starts=t_starts, angles=angles, roots=roots)


def shape_error(X, truth, diag):
    """Mean vertex distance per frame after removing the translation (which transfer leaves open), % of diag."""
    d = (X - X.mean(axis=1, keepdims=True)) - (truth - truth.mean(axis=1, keepdims=True))
    return 100.0 * np.linalg.norm(d, axis=2).mean(axis=1) / diag


# --------------------------------------------------------------------------------------------

def test_same_mesh_reproduces_source_exactly(scene):
    # Transfer onto the source's own reference is the identity map on shapes.
    X = transfer(scene["src"], scene["F"], scene["src"][0], scene["F"])
    d = (X - X.mean(1, keepdims=True)) - (scene["src"] - scene["src"].mean(1, keepdims=True))
    np.testing.assert_allclose(d, 0.0, atol=1e-9)


def test_variant_pose_correction_recovers_ground_truth(scene):
    src, F, diag = scene["src"], scene["F"], scene["diag"]
    plain = shape_error(transfer(src, F, scene["target_rest"], F), scene["truth"], diag)
    fixed = shape_error(transfer(src, F, scene["target_rest"], F, source_labels=scene["labels"]), scene["truth"], diag)
    parts = shape_error(transfer(src, F, scene["target_rest"], F, source_labels=scene["labels"], correction="parts"),
                        scene["truth"], diag)
    # Only the stretched seam faces between bones keep the corrected result off the truth.
    # Measured: smooth 0.612 % mean / 0.706 % max, parts 0.590 / 0.833 (0.866 / 1.017 when the
    # seam faces voted fully in the part rotations), plain 20 %.
    assert fixed.mean() < 0.63 and fixed.max() < 0.75, fixed
    assert parts.mean() < 0.62 and parts.max() < 0.87, parts
    assert fixed.max() < parts.max() - 0.1, (fixed.max(), parts.max())  # no seam: the worst frame improves
    assert plain.mean() > 15.0, plain
    assert fixed.mean() <= 0.05 * plain.mean(), (fixed.mean(), plain.mean())
    # Plain transfer onto the unbent target is the baseline the correction should reach.
    straight = shape_error(transfer(src, F, scene["target_straight"], F), scene["truth"], diag)
    assert straight.max() < 1.0, straight


def test_correction_order_is_S_then_P(scene):
    # With the source in its reference pose (S = I) the correction alone poses the target like the
    # source, part by part: the bent target comes out straight.
    src, F = scene["src"], scene["F"]
    X0 = transfer(src[:1], F, scene["target_rest"], F, source_labels=scene["labels"])[0]
    err = shape_error(X0[None], scene["target_straight"][None], scene["diag"])[0]
    assert err < 2.5, err
    # The composition S @ P matters once S is not the identity: P @ S would be off (checked
    # against the truth by the recovery test); here a frame whose S and P do not commute.
    P, lt = part_rotations(src[0], F, scene["target_rest"], F, None, scene["labels"])
    corrected = DeformationTransfer(scene["target_rest"], F, corrections=P[lt])
    solver = DeformationTransfer(scene["target_rest"], F)
    from nearrigid.paper.gradients import frame_gradients, reference_frames_inverse

    Vinv, _ = reference_frames_inverse(src[0], F)
    t = int(np.argmax(np.abs(scene["angles"]).sum(1)))
    S = frame_gradients(Vinv, src[t], F)
    good = shape_error(corrected.solve(S)[None], scene["truth"][t:t + 1], scene["diag"])[0]
    np.testing.assert_allclose(solver.solve(np.matmul(S, P[lt])), corrected.solve(S), atol=1e-9)
    wrong = np.matmul(P[lt], S)  # per face P @ S, passed as gradients with no correction
    bad = shape_error(solver.solve(wrong)[None], scene["truth"][t:t + 1], scene["diag"])[0]
    assert good < 2.5 and bad > 3 * good, (good, bad)


def test_part_rotations_recover_the_rest_bend(scene):
    P, lt = part_rotations(scene["src"][0], scene["F"], scene["target_rest"], scene["F"], None, scene["labels"])
    np.testing.assert_array_equal(lt, scene["labels"])
    # World rotation of each bone in the bent rest pose; P undoes it. The stretched seam faces
    # (a sixth of a bone's faces at each joint, half bent) vote with a reduced weight: measured
    # residuals 0.26, 1.24, 0.08, 1.70 degrees (0.8, 3.7, 0.2, 5.1 voting fully).
    R = np.eye(3)
    for b in range(4):
        R = R @ rotation(AXES[b], REST_BEND[b])
        residual = np.degrees(np.arccos(np.clip((np.trace(P[b] @ R) - 1) / 2, -1, 1)))
        bend = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
        assert residual < 2.0 and (b == 0 or bend > 35.0), (b, residual, bend)
        np.testing.assert_allclose(P[b] @ P[b].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(P[b]) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("corrected", [False, True])
def test_rigid_motion_of_source_gives_same_rigid_motion_of_target(scene, corrected):
    rng = np.random.default_rng(11)
    V0, F = scene["src"][0], scene["F"]
    motions = [(np.eye(3), np.zeros(3))] + [(rotation(rng.normal(size=3), rng.uniform(0.3, 2.5)), rng.normal(size=3)) for _ in range(4)]
    src = np.stack([V0 @ R.T + b for R, b in motions])
    labels = scene["labels"] if corrected else None
    X = transfer(src, F, scene["target_rest"], F, source_labels=labels)
    if not corrected:
        np.testing.assert_allclose(X[0], scene["target_rest"], atol=1e-9)
    for (R, b), Xt in zip(motions, X):
        np.testing.assert_allclose(Xt, X[0] @ R.T + b, atol=1e-8)
    # The fixed-translation mode keeps the rotation and the target's centroid.
    Y = transfer(src, F, scene["target_rest"], F, source_labels=labels, translation="fixed")
    c = Y[0].mean(0)
    for (R, _), Yt in zip(motions, Y):
        np.testing.assert_allclose(Yt, (Y[0] - c) @ R.T + c, atol=1e-8)


def test_rigid_motions_recovers_motion(scene):
    V0 = scene["src"][0]
    R = rotation((1.0, 2.0, -1.0), 1.1)
    b = np.array([0.3, -2.0, 5.0])
    Rs, bs = rigid_motions(np.stack([V0, V0 @ R.T + b]))
    np.testing.assert_allclose(Rs[1], R, atol=1e-12)
    np.testing.assert_allclose(bs[1], b, atol=1e-12)
    np.testing.assert_allclose(Rs[0], np.eye(3), atol=1e-12)


def test_solver_is_factored_once_and_batches(scene):
    src, F = scene["src"], scene["F"]
    solver = DeformationTransfer(scene["target_rest"], F)
    from nearrigid.paper.gradients import deformation_gradients

    S = deformation_gradients(src, F)
    batch = solver.solve(S)
    single = np.stack([solver.solve(S[t]) for t in range(len(S))])
    np.testing.assert_allclose(batch, single, atol=1e-12)
    assert batch.shape == (len(src), len(scene["target_rest"]), 3)
    # Identity motion keeps the centroid of the target reference (the documented pin).
    np.testing.assert_allclose(batch.mean(axis=1), np.broadcast_to(scene["target_rest"].mean(0), (len(src), 3)), atol=1e-12)
    np.testing.assert_allclose(batch[0], scene["target_rest"], atol=1e-9)


def test_two_components_are_pinned_separately(scene):
    # Two copies of the tube, far apart: each keeps its own centroid; no singular factorisation.
    V, F = scene["src"][0], scene["F"]
    V2 = np.concatenate([V, V + [10.0, 0, 0]])
    F2 = np.concatenate([F, F + len(V)])
    frames = np.stack([V2, np.concatenate([scene["src"][3], scene["src"][3] + [10.0, 0, 0]])])
    X = transfer(frames, F2, V2, F2, translation="fixed")
    n = len(V)
    np.testing.assert_allclose(X[1, :n].mean(0), V.mean(0), atol=1e-12)
    np.testing.assert_allclose(X[1, n:].mean(0), V.mean(0) + [10.0, 0, 0], atol=1e-12)
    d = X[1, :n] - X[1, :n].mean(0) - (scene["src"][3] - scene["src"][3].mean(0))
    np.testing.assert_allclose(d, 0.0, atol=1e-9)
    # The Sec. 5 correction would turn each piece in place: refused, in one line.
    with pytest.raises(InputError, match="target_F: the variant-pose correction needs the target to be one connected "
                                         "piece, got 2 separate pieces"):
        transfer(frames, F2, V2, F2, source_labels=np.r_[scene["labels"], scene["labels"]])


def test_carry_labels_majority_and_ties():
    C = np.array([[0, 0], [1, 0], [2, 0], [3, 1], [4, 1], [5, 2]])
    src_labels = np.array([2, 1, 1, 0, 3, 4])
    np.testing.assert_array_equal(carry_labels(C, src_labels, 3), [1, 0, 4])


def test_marker_correspondence_between_different_meshes(scene):
    # Source tube (12 around, 6 rings per bone) and a target tube with other proportions and
    # another tessellation (8 around, 4 rings per bone), both straight; markers on joint rings.
    Vs, Fs, vb_s, _ = tube_chain(SRC_LENGTHS, SRC_RADII, 12, 6)
    Vt, Ft, vb_t, t_starts = tube_chain(TGT_LENGTHS, TGT_RADII, 8, 4)
    rings = np.arange(5)
    ms = np.concatenate([rings[:, None] * 6 * 12 + np.array([0, 3, 6, 9])]).ravel()
    mt = np.concatenate([rings[:, None] * 4 * 8 + np.array([0, 2, 4, 6])]).ravel()
    markers = np.stack([np.r_[ms, len(Vs) - 2, len(Vs) - 1], np.r_[mt, len(Vt) - 2, len(Vt) - 1]], axis=1)
    C = marker_correspondence(Vs, Fs, Vt, Ft, markers)
    assert C.dtype == np.int64 and C.shape[1] == 2
    np.testing.assert_array_equal(np.unique(C[:, 1]), np.arange(len(Ft)))
    assert np.unique(C[:, 0]).size == len(Fs)  # both directions: every source face is used
    lt = carry_labels(C, face_bones(Fs, vb_s), len(Ft))
    assert np.mean(lt == face_bones(Ft, vb_t)) > 0.9

    # Transfer through that correspondence, plain and corrected, against the truth on this target.
    src = np.stack([pose(Vs, vb_s, np.r_[0, np.cumsum(SRC_LENGTHS)[:-1]], scene["angles"][t], *scene["roots"][t])
                    for t in range(len(scene["angles"]))])
    truth = np.stack([pose(Vt, vb_t, t_starts, scene["angles"][t], *scene["roots"][t]) for t in range(len(src))])
    diag = float(np.linalg.norm(np.ptp(Vt, axis=0)))
    straight = shape_error(transfer(src, Fs, Vt, Ft, C), truth, diag)
    assert straight.mean() < 2.0, straight
    bent = pose(Vt, vb_t, t_starts, REST_BEND)
    plain = shape_error(transfer(src, Fs, bent, Ft, C), truth, diag)
    fixed = shape_error(transfer(src, Fs, bent, Ft, C, source_labels=face_bones(Fs, vb_s)), truth, diag)
    assert fixed.mean() < 0.2 * plain.mean(), (fixed.mean(), plain.mean())
    assert fixed.mean() < 3.0, fixed


def test_identity_correspondence():
    np.testing.assert_array_equal(identity_correspondence(3), [[0, 0], [1, 1], [2, 2]])
    with pytest.raises(InputError):
        identity_correspondence(0)


def test_read_markers_text():
    np.testing.assert_array_equal(read_markers_text("2\n750, 3386\n524 3737\n"), [[750, 3386], [524, 3737]])
    with pytest.raises(InputError, match="header says 3"):
        read_markers_text("3\n1, 2\n", name="m.cons")
    with pytest.raises(InputError, match="m.cons: line 2"):
        read_markers_text("1\n1, x\n", name="m.cons")
    with pytest.raises(InputError, match="count"):
        read_markers_text("", name="m.cons")


def test_bad_inputs_raise_clear_errors(scene):
    src, F = scene["src"], scene["F"]
    with pytest.raises(InputError, match="identity"):
        transfer(src, F, scene["target_rest"], F[:-1])
    with pytest.raises(InputError, match="every target face"):
        DeformationTransfer(scene["target_rest"], F, np.array([[0, 0], [1, 1]]))
    with pytest.raises(InputError, match="source_gradients"):
        DeformationTransfer(scene["target_rest"], F).solve(np.zeros((3, 3, 3)))
    with pytest.raises(InputError, match="translation"):
        transfer(src, F, scene["target_rest"], F, translation="drift")
    with pytest.raises(InputError, match="source_labels"):
        transfer(src, F, scene["target_rest"], F, source_labels=np.zeros(len(F) - 1, dtype=np.int64))
    with pytest.raises(InputError, match="markers"):
        marker_correspondence(src[0], F, scene["target_rest"], F, np.array([[0, len(src[0])]]))


def test_marker_correspondence_ignores_source_units_and_placement():
    # The same correspondence (up to a few faces) whether the source is in other units and placed
    # elsewhere: the markers are fitted first, in the source's normalised frame.
    Vs, Fs, _, _ = tube_chain(SRC_LENGTHS, SRC_RADII, 12, 6)
    Vt, Ft, _, _ = tube_chain(TGT_LENGTHS, TGT_RADII, 8, 4)
    rings = np.arange(5)
    ms = (rings[:, None] * 6 * 12 + np.array([0, 3, 6, 9])).ravel()
    mt = (rings[:, None] * 4 * 8 + np.array([0, 2, 4, 6])).ravel()
    markers = np.stack([ms, mt], axis=1)
    a = marker_correspondence(Vs, Fs, Vt, Ft, markers)
    moved = 3.7 * Vs @ rotation((1.0, 1.0, 0.0), 0.8).T + [5.0, -2.0, 1.0]
    b = marker_correspondence(moved, Fs, Vt, Ft, markers)
    ta = {tuple(r) for r in a}
    tb = {tuple(r) for r in b}
    assert len(ta & tb) >= 0.97 * max(len(ta), len(tb))


# --------------------------------------------------------------------------------------------
# pipeline.transfer_job on small files

@pytest.fixture()
def files(tmp_path, scene):
    from pipeline.io.writers import write_animation, write_obj

    names = ["rest"] + [f"{t:04d}" for t in range(1, len(scene["src"]))]
    write_animation(tmp_path / "src", scene["src"], scene["F"], names, fmt="obj")
    write_obj(tmp_path / "target.obj", scene["target_rest"], scene["F"])
    return tmp_path


def test_transfer_job_writes_frames_labels_and_report(files, scene):
    from pipeline.io.readers import read_animation
    from pipeline.transfer_job import transfer_animation

    calls = []
    report = transfer_animation(files / "src", files / "target.obj", files / "out", source_labels=scene["labels"],
                                progress=lambda i, n: calls.append((i, n)))
    assert calls[-1] == (len(scene["src"]), len(scene["src"]))
    back = read_animation(files / "out" / "frames", reference="target_from_rest.obj")
    assert back.frame_names[0] == "target_from_rest" and back.n_frames == len(scene["src"])
    err = shape_error(back.frames, scene["truth"], scene["diag"])
    assert err.mean() < 1.5, err  # the corrected transfer, through files
    np.testing.assert_array_equal(np.load(files / "out" / "labels.npy"), scene["labels"])
    assert report["correspondence"]["kind"] == "identity"
    assert set(report["timings"]) >= {"read", "correspondence", "segmentation", "transfer", "write", "total"}
    import json

    assert json.loads((files / "out" / "report.json").read_text())["frames"] == len(scene["src"])

    plain = transfer_animation(files / "src", files / "target.obj", files / "plain", plain=True, fmt="npz")
    assert plain["segmentation"] is None and not (files / "plain" / "labels.npy").exists()
    data = np.load(files / "plain" / "transferred.npz")
    np.testing.assert_allclose(data["frames"][0], scene["target_rest"], atol=1e-9)


def test_transfer_job_errors_name_the_file(files, scene, tmp_path):
    from pipeline.errors import InputError as FileError
    from pipeline.transfer_job import transfer_animation
    from pipeline.io.writers import write_obj

    other = tmp_path / "other.obj"
    write_obj(other, scene["target_rest"], scene["F"][:-3])
    with pytest.raises(FileError, match=r"other\.obj: has other connectivity.*--markers"):
        transfer_animation(files / "src", other, tmp_path / "o1", plain=True)
    marker_files = {
        "bad.cons": ("2\n0, 1\n", r"header says 2"),
        "far.cons": ("1\n0, 99999\n", r"pair 1 has target vertex 99999, out of range: the target mesh has \d+ vertices"),
        "negative.cons": ("2\n0, 1\n-4, 2\n", r"pair 2 has source vertex -4, out of range"),
        "twice.cons": ("3\n0, 1\n5, 2\n7, 1\n", r"pairs 1 and 3 both use target vertex 1"),
    }
    for i, (name, (text, message)) in enumerate(marker_files.items(), start=2):
        (tmp_path / name).write_text(text)
        with pytest.raises(FileError, match=name.replace(".", r"\.") + ": " + message):
            transfer_animation(files / "src", other, tmp_path / f"o{i}", markers=tmp_path / name, plain=True,
                               cache_dir=False)
    with pytest.raises(FileError, match=r"missing\.cons: no such marker file"):
        transfer_animation(files / "src", other, tmp_path / "o6", markers=tmp_path / "missing.cons", plain=True)
    # Two pieces: the correction would turn the second one in place, detached from the first.
    from pipeline.io.writers import write_animation

    V, F, src = scene["target_rest"], scene["F"], scene["src"]
    F2 = np.concatenate([F, F + len(V)])
    write_animation(tmp_path / "src2", np.concatenate([src, src + [5.0, 0.0, 0.0]], axis=1), F2,
                    ["rest"] + [f"{t:04d}" for t in range(1, len(src))], fmt="obj")
    pieces = tmp_path / "pieces.obj"
    write_obj(pieces, np.concatenate([V, V + [5.0, 0.0, 0.0]]), F2)
    with pytest.raises(FileError, match=r"pieces\.obj: the variant-pose correction needs the target to be one "
                                         r"connected piece, got 2 separate pieces"):
        transfer_animation(tmp_path / "src2", pieces, tmp_path / "o7", source_labels=np.r_[scene["labels"], scene["labels"]])
    transfer_animation(tmp_path / "src2", pieces, tmp_path / "plain2", plain=True)  # plain transfer takes it
    written = {p.name for p in tmp_path.iterdir()}
    assert not written & {f"o{i}" for i in range(1, 8)} and not [n for n in written if ".tmp-" in n]  # nothing written


def test_transfer_job_caches_marker_correspondence(tmp_path):
    from pipeline.transfer_job import cached_marker_correspondence

    Vs, Fs, _, _ = tube_chain(SRC_LENGTHS, SRC_RADII, 12, 6)
    Vt, Ft, _, _ = tube_chain(TGT_LENGTHS, TGT_RADII, 8, 4)
    mk = np.stack([np.arange(5) * 72, np.arange(5) * 32], axis=1)
    C1, i1 = cached_marker_correspondence(Vs, Fs, Vt, Ft, mk, cache_dir=tmp_path)
    C2, i2 = cached_marker_correspondence(Vs, Fs, Vt, Ft, mk, cache_dir=tmp_path)
    assert not i1["cached"] and i2["cached"] and i1["cache_file"] == i2["cache_file"]
    np.testing.assert_array_equal(C1, C2)
    # Other markers, other key; a damaged cache file is recomputed and replaced.
    _, i3 = cached_marker_correspondence(Vs, Fs, Vt, Ft, mk[:4], cache_dir=tmp_path)
    assert not i3["cached"] and i3["cache_file"] != i1["cache_file"]
    Path(i1["cache_file"]).write_bytes(b"not an npy")
    C4, i4 = cached_marker_correspondence(Vs, Fs, Vt, Ft, mk, cache_dir=tmp_path)
    assert not i4["cached"]
    np.testing.assert_array_equal(C4, C1)
