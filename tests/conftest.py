"""Shared fixtures: small synthetic animations and the real animations in ../shared/data."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

# The benchmarks and the tests look for the shared animations the same way.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from benchlib import default_data  # noqa: E402

SHARED_DATA = default_data()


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


@pytest.fixture(scope="session")
def creature(tmp_path_factory):
    """A synthetic quadruped large enough to be simplified (coarse-to-fine path), with its known parts."""
    import nearrigid

    a = nearrigid.articulated_animation(target_faces=5000, n_frames=16, seed=5)
    path = tmp_path_factory.mktemp("creature") / "creature.npz"
    np.savez(path, frames=a.frames, faces=a.faces)
    return path, a
