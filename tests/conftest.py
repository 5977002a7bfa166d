"""Shared fixtures: small synthetic animations and the real animations in ../shared/data."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

# The benchmarks and the tests look for the shared animations the same way.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from benchlib import default_data  # noqa: E402

SHARED_DATA = default_data()


#: Under mutation testing, test files that only exercise the rigid refinement on top of the
#: paper's stages: a mutant of a paper module (gradients ... boundary) does not run them.
REFINEMENT_TESTS = ("tests/test_refine.py", "tests/test_known_parts.py")
PAPER_MODULES = ("gradients", "dual_graph", "boundary", "features", "clustering")


def pytest_collection_modifyitems(config, items):
    """Under mutation testing (scripts/mutation) run a mutant's quickest tests first.

    mutmut runs the tests that reach a mutant's function with ``-x``, in no particular order: the
    first failure ends the run, so putting the quick unit tests before the end-to-end ones makes
    a killed mutant cost its cheapest killing test. A surviving mutant runs them all, so those of
    the paper's modules skip the refinement's end-to-end tests (a mutant only they would kill
    counts as surviving: the score can only be understated). Outside a mutant's run nothing changes.
    """
    mutant = os.environ.get("MUTANT_UNDER_TEST", "")
    if "__mutmut_" not in mutant:
        return
    if mutant.split(".")[1] in PAPER_MODULES:
        dropped = [item for item in items if item.nodeid.startswith(REFINEMENT_TESTS)]
        if dropped:
            config.hook.pytest_deselected(items=dropped)
            items[:] = [item for item in items if not item.nodeid.startswith(REFINEMENT_TESTS)]
    try:
        durations = json.loads(Path("mutmut-stats.json").read_text(encoding="utf-8"))["duration_by_test"]
    except (OSError, ValueError, KeyError):
        return
    items.sort(key=lambda item: durations.get(item.nodeid, 0.0))


def random_rotation(rng) -> np.ndarray:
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


@pytest.fixture(scope="session")
def shared_data() -> Path:
    # CI always has ../shared beside the clone: a missing folder is a failure, not a skip.
    assert SHARED_DATA.is_dir(), f"expected the shared animations at {SHARED_DATA}"
    return SHARED_DATA


@pytest.fixture(scope="session")
def two_bone():
    from nearrigid.synthetic import two_bone_bend

    return two_bone_bend(n_frames=10)


@pytest.fixture(scope="session")
def quadruped():
    from nearrigid.synthetic import articulated_animation

    return articulated_animation("quadruped", n_frames=16)


@pytest.fixture(scope="session")
def chain():
    from nearrigid.synthetic import articulated_animation

    return articulated_animation("chain", n_frames=12)


@pytest.fixture(scope="session")
def lion(shared_data):
    from pipeline.io.readers import read_animation

    return read_animation(shared_data / "lion-poses")
