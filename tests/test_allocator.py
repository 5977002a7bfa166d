"""glibc malloc thresholds of the CLI's process: freed large temporaries are reused, not faulted in again."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Temporaries of 1..24 MiB, each a little larger than the last, twice over, as a run's per-stage
# arrays are: glibc's adaptive threshold maps every one that is larger than any freed so far.
_PROBE = """
import resource, sys
import numpy as np
if sys.argv[1] == "tuned":
    from pipeline.allocator import tune_allocator
    assert tune_allocator()
sizes = [(1 << 20) * k for k in range(1, 25)] * 2
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for s in sizes:
    a = np.ones(s // 8)
    del a
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], cwd=ROOT, capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


def test_tuned_thresholds_reuse_freed_blocks_instead_of_faulting_them_in_again():
    default, tuned = _faults("default"), _faults("tuned")
    # Default: every new size is a fresh mmap (~75k pages touched in all); tuned: the heap grows
    # to the largest block once (24 MiB, ~6k pages) and every later block reuses it.
    assert tuned < 0.5 * default, (tuned, default)
    assert tuned < 12_000, tuned


def test_tune_allocator_is_applied_on_this_platform():
    from pipeline.allocator import tune_allocator

    # CI and the bench run on Linux with glibc, where it must take effect.
    assert sys.platform.startswith("linux")
    assert tune_allocator() is True


def test_tune_allocator_switches_numpy_huge_pages_off():
    probe = (
        "from numpy._core import multiarray\n"
        "from pipeline.allocator import tune_allocator\n"
        "multiarray._set_madvise_hugepage(True)\n"
        "tune_allocator()\n"
        "print(multiarray._set_madvise_hugepage(True))\n"  # the state tune_allocator left
    )
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_the_command_line_process_runs_without_numpy_huge_pages(tmp_path):
    # The CLI's main() applies the policy before any command runs (here: a command that fails fast).
    probe = (
        "import sys\n"
        "from numpy._core import multiarray\n"
        "from pipeline import cli\n"
        "multiarray._set_madvise_hugepage(True)\n"
        f"sys.argv = ['nearrigid', 'info', {str(tmp_path / 'missing.obj')!r}]\n"
        "code = cli.main()\n"
        "print(code, multiarray._set_madvise_hugepage(True))\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=True)
    code, state = out.stdout.split()
    assert code == "2" and state == "False", out.stdout + out.stderr
