"""The CLI's process tells OpenBLAS's idle threads to sleep, before numpy is imported, and keeps a value the user set."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# The program's own path (main without argv), with the policy call observed: the value it leaves
# and whether numpy was already imported when it ran.
_PROBE = """
import os, sys
import pipeline.blas_wait as b
real = b.blas_threads_sleep
def watched():
    took = real()
    print("numpy-before", "numpy" in sys.modules, "effect", took, "value", os.environ["OPENBLAS_THREAD_TIMEOUT"], flush=True)
    return took
b.blas_threads_sleep = watched
import pipeline.cli
sys.argv = ["nearrigid", "info", sys.argv[1]]
code = pipeline.cli.main()
import numpy  # the CLI imported it after the policy call
print("numpy-after", "numpy" in sys.modules, "exit", code)
"""


def _probe(tmp_path, env_value=None):
    import numpy as np

    from nearrigid.testing.synthetic import two_bone_bend

    a = two_bone_bend(n_frames=3, target_faces=200)
    path = tmp_path / "bend.npz"
    np.savez(path, frames=a.frames, faces=a.faces)
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_THREAD_TIMEOUT"}
    if env_value is not None:
        env["OPENBLAS_THREAD_TIMEOUT"] = env_value
    out = subprocess.run([sys.executable, "-c", _PROBE, str(path)], cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    return out.stdout.split()


def test_cli_sets_the_timeout_before_numpy_loads(tmp_path):
    words = _probe(tmp_path)
    assert words[:6] == ["numpy-before", "False", "effect", "True", "value", "4"], words
    assert words[-4:] == ["numpy-after", "True", "exit", "0"], words


def test_a_timeout_the_user_set_is_kept(tmp_path):
    words = _probe(tmp_path, env_value="12")
    assert words[5] == "12", words


def test_library_import_leaves_the_environment_alone():
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_THREAD_TIMEOUT"}
    probe = "import os, nearrigid, pipeline.run; print(os.environ.get('OPENBLAS_THREAD_TIMEOUT', 'unset'))"
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "unset"
