"""Shared fixtures: small synthetic animations and the real animations in ../shared/data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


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
    from pipeline.readers import read_animation

    return read_animation(shared_data / "lion-poses")
