"""RefineParams (nearrigid.refinement.params): one record of the refinement's parameters, from segment() down."""

import dataclasses

import numpy as np
import pytest

import nearrigid
from nearrigid import constants
from nearrigid.refinement import split_merge as split_merge_module
from nearrigid.refinement.params import RefineParams, as_refine_params
from nearrigid.refinement.refine import refine
from nearrigid.refinement.split_merge import split_merge


@pytest.fixture(scope="module")
def bend():
    return nearrigid.two_bone_bend(n_frames=6, target_faces=800, angle_deg=70.0)


def test_the_defaults_are_the_constants():
    p = RefineParams()
    assert (p.lam, p.deformation_weight, p.reach) == (constants.REFINE_LAMBDA, constants.REFINE_ALPHA, constants.REFINE_REACH)
    assert (p.max_iterations, p.max_sweeps, p.part_cost) == (constants.REFINE_MAX_ITERATIONS, constants.REFINE_MAX_SWEEPS,
                                                             constants.SPLIT_MERGE_PART_COST)


def test_overrides_replace_fields_and_are_checked():
    p = as_refine_params(RefineParams(lam=2.0), max_iterations=1)
    assert p == RefineParams(lam=2.0, max_iterations=1)
    assert as_refine_params() == RefineParams()
    base = RefineParams(reach=0.1)
    assert base.updated() is base
    with pytest.raises(nearrigid.InputError, match="unknown refinement parameter.*alpha"):
        as_refine_params(None, alpha=0.3)
    with pytest.raises(nearrigid.InputError, match="max_iterations"):
        as_refine_params(None, max_iterations=0)
    with pytest.raises(nearrigid.InputError, match="refine_params: expected a RefineParams"):
        as_refine_params({"lam": 1.0})


def test_refine_and_split_merge_take_the_record_or_its_fields_alike(bend):
    X, F = bend.frames, bend.faces
    start = (X[0][F].mean(axis=1)[:, 0] > 0.3).astype(np.int64)  # a cut off the joint
    one = refine(X, F, start, refine_params=RefineParams(max_iterations=1, lam=3.0))
    np.testing.assert_array_equal(one.labels, refine(X, F, start, max_iterations=1, lam=3.0).labels)
    np.testing.assert_array_equal(one.energy, refine(X, F, start, max_iterations=1, lam=3.0).energy)
    cheap = split_merge(X, F, start, refine_params=RefineParams(part_cost=0.0))
    np.testing.assert_array_equal(cheap.labels, split_merge(X, F, start, part_cost=0.0).labels)
    # A higher part cost never gives more parts.
    dear = split_merge(X, F, start, refine_params=RefineParams(part_cost=1e6))
    assert dear.n_parts <= cheap.n_parts
    with pytest.raises(nearrigid.InputError, match="unknown refinement parameter"):
        refine(X, F, start, alpha=0.2)


def test_segment_hands_its_refine_params_to_the_search(bend, monkeypatch):
    seen = []
    inner = split_merge_module.split_merge

    def spy(*args, **kwargs):
        seen.append(kwargs.get("refine_params"))
        return inner(*args, **kwargs)

    monkeypatch.setattr(split_merge_module, "split_merge", spy)
    p = RefineParams(lam=4.0, part_cost=0.5)
    seg = nearrigid.segment(bend.frames, bend.faces, refine_params=p)
    assert seen == [p]
    default = nearrigid.segment(bend.frames, bend.faces)
    assert seen[-1] is None
    again = nearrigid.segment(bend.frames, bend.faces, refine_params=RefineParams())
    np.testing.assert_array_equal(again.labels, default.labels)  # the defaults are RefineParams()'s
    assert seg.n_parts >= 1
    with pytest.raises(nearrigid.InputError, match="refine_params"):
        nearrigid.segment(bend.frames, bend.faces, refine_params=dataclasses.asdict(p))
