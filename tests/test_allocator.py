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
