"""Any finite coordinate scale: the unit frame, and segment / rigid fits / reports / transfer at 1e-200 .. 1e200."""

from __future__ import annotations

import json

import numpy as np
import pytest

import nearrigid
from nearrigid.unit_frame import IDENTITY, UnitFrame, unit_frame
from pipeline.animation import Animation
from pipeline.cli import main
from pipeline.run import PipelineParams, segment_animation

from helpers import random_rotation

#: Scales the issue names; 1e6 is not a power of two, so nothing here is exact by accident.
SCALES = (1e-200, 1e-6, 1e6, 1e200)
#: Translations are compared to this fraction of the animation's size.
REL = 1e-9


@pytest.fixture(scope="module")
def small():
    from nearrigid.testing.synthetic import articulated_animation

    return articulated_animation("quadruped", n_frames=8)  # 1956 faces, 13 parts


# ----------------------------------------------------------------------------- the frame itself


def test_unit_frame_centres_and_scales_the_reference_box():
    V = np.array([[-3.0, 1.0, 10.0], [5.0, 2.0, 10.5], [1.0, 1.5, 10.2]])
    f = unit_frame(V)
    np.testing.assert_allclose(f.center, [1.0, 1.5, 10.25], rtol=0, atol=1e-15)
    assert f.scale == 4.0  # the largest half-extent
    U = f.to_unit(V)
    np.testing.assert_allclose(U.min(axis=0), [-1.0, -0.125, -0.0625], rtol=0, atol=1e-15)
    np.testing.assert_allclose(U.max(axis=0), [1.0, 0.125, 0.0625], rtol=0, atol=1e-15)
    np.testing.assert_allclose(f.from_unit(U), V, rtol=0, atol=1e-14)
    assert unit_frame(U).is_identity and unit_frame(U).to_unit(U) is U  # applying it twice copies nothing


@pytest.mark.parametrize("s", [1e-300, 1e300, 1.7e308])
def test_unit_frame_never_overflows(s):
    V = np.array([[-1.0, -0.5, 0.0], [1.0, 0.5, 0.25], [0.0, 0.0, 0.1]]) * s
    f = unit_frame(V)
    U = f.to_unit(V)
    assert np.all(np.isfinite(U))
    np.testing.assert_allclose(U, V / s - [0.0, 0.0, 0.125], rtol=0, atol=1e-15)
    np.testing.assert_allclose(f.from_unit(U) / s, V / s, rtol=0, atol=1e-15)


def test_coincident_points_give_the_identity():
    assert unit_frame(np.ones((4, 3))) is IDENTITY


def test_translations_map_rigid_motions_between_frames():
    rng = np.random.default_rng(3)
    f = UnitFrame(center=np.array([1e6, -2e6, 3e5]), scale=7.5e5)
    R = np.stack([random_rotation(rng) for _ in range(5)])
    t = rng.normal(size=(5, 3)) * 1e6
    P = rng.normal(size=(20, 3)) * 1e6
    tu = f.translations_to_unit(R, t)
    # x' = R x + t in input units is x_u' = R x_u + t_u in unit coordinates.
    lhs = f.to_unit(np.einsum("kab,vb->kva", R, P) + t[:, None])
    rhs = np.einsum("kab,vb->kva", R, f.to_unit(P)) + tu[:, None]
    np.testing.assert_allclose(lhs, rhs, rtol=0, atol=1e-9)
    np.testing.assert_allclose(f.translations_from_unit(R, tu), t, rtol=1e-12, atol=1e-6)


# ----------------------------------------------------------------------------- nearrigid API


def test_core_segment_is_scale_free(small):
    base = nearrigid.segment(small.frames, small.faces)
    assert base.n_parts > 3
    for s in SCALES:
        seg = nearrigid.segment(small.frames * s, small.faces)
        np.testing.assert_array_equal(seg.labels, base.labels, err_msg=f"scale {s}")
        # D_ij is an inverse length (Eq. 4 divides by Geod).
        np.testing.assert_allclose(seg.D * s, base.D, rtol=1e-9, atol=1e-12 * base.D.max())
        np.testing.assert_allclose(seg.D_scale * s, base.D_scale, rtol=1e-9)


def test_rigid_fits_and_error_are_scale_free(small):
    labels = nearrigid.validate.compact_labels(small.face_parts)
    vp = nearrigid.vertex_labels(small.frames[0], small.faces, labels)
    R0, t0 = nearrigid.fit_rigid_motions(small.frames, vp)
    err0 = nearrigid.rigidity_error(small.frames, small.faces, labels)
    size = np.ptp(small.frames[0], axis=0).max()
    for s in SCALES:
        X = small.frames * s
        np.testing.assert_array_equal(nearrigid.vertex_labels(X[0], small.faces, labels), vp)
        R, t = nearrigid.fit_rigid_motions(X, vp)
        np.testing.assert_allclose(R, R0, rtol=0, atol=1e-10)
        np.testing.assert_allclose(t / s, t0, rtol=0, atol=REL * size)
        err = nearrigid.rigidity_error(X, small.faces, labels, vertex_part=vp, motions=(R, t))
        assert np.isfinite(err.overall)
        np.testing.assert_allclose(err.per_part, err0.per_part, rtol=1e-7, atol=1e-9)


def test_vertex_labels_ties_do_not_depend_on_round_off():
    # A regular grid: every face has the same area, so boundary vertices are decided by the tie
    # rule; at a scale that is not a power of two the areas differ in the last bits.
    n = 12
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float), indexing="ij")
    V = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1) * 0.1 + 0.37
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    labels = (V[F].mean(axis=1)[:, 0] > 0.37 + 0.55).astype(np.int64)
    base = nearrigid.vertex_labels(V, F, labels)
    for s in (1e6 / 3, 1e-6 * 7, 1.1):
        np.testing.assert_array_equal(nearrigid.vertex_labels(V * s + 5.0 * s, F, labels), base, err_msg=f"scale {s}")


# ----------------------------------------------------------------------------- the pipeline


def test_segment_animation_is_scale_free(small):
    params = PipelineParams(target_faces=800)
    anim = Animation(small.frames, small.faces, source="unit")
    base = segment_animation(anim, params)
    assert base.coarse is not None and base.n_parts > 3
    size = np.ptp(small.frames[0], axis=0).max()
    for s in SCALES:
        res = segment_animation(Animation(small.frames * s, small.faces, source=f"x{s:g}"), params)
        np.testing.assert_array_equal(res.labels, base.labels, err_msg=f"scale {s}")
        np.testing.assert_array_equal(res.coarse.faces, base.coarse.faces)
        np.testing.assert_allclose(res.R, base.R, rtol=0, atol=1e-10)
        np.testing.assert_allclose(res.t / s, base.t, rtol=0, atol=REL * size)
        np.testing.assert_allclose(res.coarse.frames[0] / s, base.coarse.frames[0], rtol=0, atol=REL * size)
        # A quadric-optimal coarse vertex off the surface can be equally near two fine faces; which
        # one it rides on in later frames is then round-off (a few vertices, far below a part).
        moved = np.abs(res.coarse.frames / s - base.coarse.frames).max(axis=(0, 2)) > REL * size
        assert moved.sum() <= 0.01 * len(moved)
        np.testing.assert_allclose(res.coarse.frames / s, base.coarse.frames, rtol=0, atol=1e-3 * size)
        np.testing.assert_allclose(res.D * s, base.D, rtol=1e-9, atol=1e-12 * base.D.max())
        np.testing.assert_allclose(res.segmentation.D * s, base.segmentation.D, rtol=1e-9,
                                   atol=1e-12 * base.segmentation.D.max())
        assert res.rigidity.overall == pytest.approx(base.rigidity.overall, rel=1e-7)


def test_cli_segment_and_info_at_1e200_write_input_units(small, tmp_path, capsys):
    outs = {}
    for s in (1.0, 1e200, 1e-200):
        src = tmp_path / f"anim{s:g}.npz"
        np.savez(src, frames=small.frames * s, faces=small.faces)
        out = tmp_path / f"out{s:g}"
        assert main(["segment", str(src), "-o", str(out), "-q", "--target-faces", "800"]) == 0
        outs[s] = out
        assert main(["info", str(src)]) == 0
    info = capsys.readouterr().out
    assert "diagonal 1.0" not in info and "max displacement 0 " not in info
    base = json.loads((outs[1.0] / "report.json").read_text())
    rigid0 = np.load(outs[1.0] / "rigid.npz")
    size = np.ptp(small.frames[0], axis=0).max()
    for s in (1e200, 1e-200):
        out = outs[s]
        np.testing.assert_array_equal(np.load(out / "labels.npy"), np.load(outs[1.0] / "labels.npy"))
        rigid = np.load(out / "rigid.npz")
        np.testing.assert_allclose(rigid["R"], rigid0["R"], rtol=0, atol=1e-10)
        np.testing.assert_allclose(rigid["t"] / s, rigid0["t"], rtol=0, atol=REL * size)
        rep = json.loads((out / "report.json").read_text())
        assert rep["rigidity_error"] == pytest.approx(base["rigidity_error"], rel=1e-7)
        inp, inp0 = rep["input"], base["input"]
        assert inp["bbox_diagonal"] == pytest.approx(inp0["bbox_diagonal"] * s, rel=1e-12)
        assert inp["bbox_diagonal_all_frames"] == pytest.approx(inp0["bbox_diagonal_all_frames"] * s, rel=1e-12)
        assert inp["max_displacement"] == pytest.approx(inp0["max_displacement"], rel=1e-9) and inp0["max_displacement"] > 0.1
        assert inp["degenerate_faces"] == inp0["degenerate_faces"]
        for p, p0 in zip(rep["parts"], base["parts"]):
            assert p["area_fraction"] == pytest.approx(p0["area_fraction"], rel=1e-9)
            assert p["area"] is None  # 1e400 and 1e-400 are not float64 numbers: null, not inf or 0
        from pipeline.io.readers import read_mesh

        V, _ = read_mesh(out / "segments.ply")  # the reference pose, in the input's units
        np.testing.assert_allclose(V / s, small.frames[0], rtol=0, atol=1e-6 * size)  # PLY stores float32
        coarse = np.load(out / "coarse.npz")
        np.testing.assert_allclose(coarse["frames"][0] / s, np.load(outs[1.0] / "coarse.npz")["frames"][0], rtol=0,
                                   atol=REL * size)


def test_transfer_at_1e6_and_1e200_is_the_unit_transfer_scaled(small, tmp_path):
    from pipeline.io.writers import write_ply
    from pipeline.transfer_job import transfer_animation

    frames = {}
    for s in (1.0, 1e6, 1e200):
        src = tmp_path / f"src{s:g}.npz"
        np.savez(src, frames=small.frames * s, faces=small.faces)
        # The target is the source in another pose (same connectivity): the variant-pose case.
        tgt = write_ply(tmp_path / f"target{s:g}.ply", small.frames[5] * s, small.faces, double=True)
        out = tmp_path / f"out{s:g}"
        report = transfer_animation(src, tgt, out, segment_params={}, cache_dir=False)
        assert report["segmentation"]["parts"] > 3
        frames[s] = np.load(out / "transferred.npz")["frames"]
        labels = np.load(out / "labels.npy")
        if s == 1.0:
            labels0 = labels
        np.testing.assert_array_equal(labels, labels0)
    size = np.ptp(small.frames[0], axis=0).max()
    for s in (1e6, 1e200):
        np.testing.assert_allclose(frames[s] / s, frames[1.0], rtol=0, atol=1e-9 * size, err_msg=f"scale {s}")
    # The transfer really moved the target (not a copy of it).
    assert np.abs(frames[1.0][1:] - frames[1.0][0]).max() > 0.05 * size


def test_marker_correspondence_at_1e200_is_the_unit_one(small):
    from nearrigid.transfer.correspondence import marker_correspondence

    V, F, target = small.frames[0], small.faces, small.frames[3]
    rng = np.random.default_rng(0)
    markers = np.repeat(rng.choice(len(V), 12, replace=False)[:, None], 2, axis=1)
    C0, D0 = marker_correspondence(V, F, target, F, markers, return_deformed=True)
    # Unit frame or not, nricp's sparse system was exactly singular here at 1e200.
    C, D = marker_correspondence(V * 1e200, F, target * 1e200, F, markers, return_deformed=True)
    np.testing.assert_array_equal(C, C0)
    np.testing.assert_allclose(D / 1e200, D0, rtol=0, atol=1e-9 * np.ptp(V, axis=0).max())


def test_a_frame_too_far_for_float64_is_one_clear_error(small):
    from pipeline.errors import InputError

    X = small.frames * 1e-300
    X[-1] += 1e300  # 1e600 reference sizes away: not representable in the unit frame
    with pytest.raises(InputError, match="far.npz: coordinates span more than float64 can hold"):
        segment_animation(Animation(X, small.faces, source="far.npz"))
