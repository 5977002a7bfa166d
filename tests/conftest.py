"""Shared fixtures: small synthetic animations and the real animations in ../shared/data."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers import SHARED_DATA, random_rotation, read_plain_obj  # noqa: F401 (the fixtures' helpers)


#: Under mutation testing (scripts/mutation), what a mutant of one of the paper's modules runs
#: (of the tests that reach its function): the unit tests and the quick end-to-end checks of the
#: known parts. The refinement's end-to-end tests and the slower whole-pipeline ones are left to
#: the mutants of refine / split_merge. A mutant only a skipped test would kill counts as
#: surviving: the score is understated, never inflated.
PAPER_MODULES = ("gradients", "dual_graph", "boundary", "features", "clustering")
PAPER_MUTANT_TESTS = (
    "tests/test_gradients.py", "tests/test_dual_graph.py", "tests/test_clustering.py", "tests/test_features.py",
    "tests/test_large.py", "tests/test_pooling.py::test_identity", "tests/test_pooling.py::test_pooling",
    "tests/test_pooling.py::test_coarse", "tests/test_boundary.py::test_min_cut",
    "tests/test_segment.py::test_articulated_shapes_match_their_known_parts",
    "tests/test_segment.py::test_two_bone_bend_is_cut_at_the_joint_within_one_ring",
    "tests/test_segment.py::test_rigid_motion_of_the_whole_mesh_gives_one_part",
    "tests/test_segment.py::test_bad_input", "tests/test_segment.py::test_parameters",
)
#: The Sec. 3.4 tests, for the boundary module's mutants only.
BOUNDARY_MUTANT_TESTS = ("tests/test_boundary.py",)


def _mutation_keeps(module: str, nodeid: str) -> bool:
    if module not in PAPER_MODULES:
        return True
    return nodeid.startswith(PAPER_MUTANT_TESTS) or (module == "boundary" and nodeid.startswith(BOUNDARY_MUTANT_TESTS))


def pytest_collection_modifyitems(config, items):
    """Under mutation testing (scripts/mutation) run a mutant's quickest tests first.

    mutmut runs the tests that reach a mutant's function with ``-x``, in no particular order: the
    first failure ends the run, so putting the quick unit tests before the end-to-end ones makes
    a killed mutant cost its cheapest killing test. A surviving mutant runs them all, so a paper
    module's mutant runs only :data:`PAPER_MUTANT_TESTS` of them. Outside a mutant's run nothing
    changes.
    """
    mutant = os.environ.get("MUTANT_UNDER_TEST", "")
    if "__mutmut_" not in mutant:
        return
    module = mutant.split(".")[-2]  # nearrigid.<folder>.<module>.<mutant>: the module's own name
    dropped = [item for item in items if not _mutation_keeps(module, item.nodeid)]
    if dropped:
        config.hook.pytest_deselected(items=dropped)
        items[:] = [item for item in items if _mutation_keeps(module, item.nodeid)]
    try:
        durations = json.loads(Path("mutmut-stats.json").read_text(encoding="utf-8"))["duration_by_test"]
    except (OSError, ValueError, KeyError):
        return
    items.sort(key=lambda item: durations.get(item.nodeid, 0.0))




@pytest.fixture(scope="session")
def shared_data() -> Path:
    # CI always has ../shared beside the clone: a missing folder is a failure, not a skip.
    assert SHARED_DATA.is_dir(), f"expected the shared animations at {SHARED_DATA}"
    return SHARED_DATA


@pytest.fixture(scope="session")
def two_bone():
    from nearrigid.testing.synthetic import two_bone_bend

    return two_bone_bend(n_frames=10)


@pytest.fixture(scope="session")
def quadruped():
    from nearrigid.testing.synthetic import articulated_animation

    return articulated_animation("quadruped", n_frames=16)


@pytest.fixture(scope="session")
def chain():
    from nearrigid.testing.synthetic import articulated_animation

    return articulated_animation("chain", n_frames=12)


@pytest.fixture(scope="session")
def lion(shared_data):
    from pipeline.io.readers import read_animation

    return read_animation(shared_data / "lion-poses")


@pytest.fixture(scope="session")
def creature(tmp_path_factory):
    """A synthetic quadruped large enough to be simplified (coarse-to-fine path), with its known parts."""
    import nearrigid

    a = nearrigid.articulated_animation(target_faces=5000, n_frames=16, seed=5)
    path = tmp_path_factory.mktemp("creature") / "creature.npz"
    np.savez(path, frames=a.frames, faces=a.faces)
    return path, a


@pytest.fixture(scope="module")
def segmented(tmp_path_factory):
    """A quadruped animation (.npz) and its segment result folder (export, export-format and cache tests)."""
    from nearrigid.testing.synthetic import articulated_animation
    from pipeline.cli import main
    from pipeline.io.writers import write_animation

    anim = articulated_animation("quadruped", n_frames=8, blend=0.1)
    base = tmp_path_factory.mktemp("export")
    npz = write_animation(base / "quadruped.npz", anim.frames, anim.faces, fmt="npz")[0]
    out = base / "seg"
    assert main(["segment", str(npz), "-o", str(out), "-q"]) == 0
    return anim, npz, out
