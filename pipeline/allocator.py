"""Memory policy of a process that is ours (the CLI, a batch worker): glibc's malloc thresholds at their ceilings, no huge pages for numpy.

A run allocates and frees thousands of temporaries of 0.1-30 MB (per-frame gradients, moment
tables, cost blocks). glibc serves a request above ``M_MMAP_THRESHOLD`` (128 KiB at start) with
a fresh ``mmap``, whose pages are faulted in and zeroed by the kernel on first touch and handed
back on ``free``; the threshold only ratchets up to each freed block's size, one size at a time,
and the heap's top is trimmed back to the system above ``M_TRIM_THRESHOLD``. So most large
temporaries of a run cost page faults again and again. Setting the two to the ceilings the
adaptive rule would reach anyway (32 MiB, twice that) from the start lets freed blocks be reused:
horse-gallop from its OBJ folder took 37k minor page faults instead of 63k (imports alone: 11k)
and 0.1-0.3 s less system time on the shared 2-core machine while the kernel had no transparent
huge pages to spare; when it has (numpy asks for them above 4 MiB) both take ~42k and the gain
is small. Blocks above 32 MiB (large meshes' arrays) are still mapped and unmapped as before:
peak memory grows by at most the kept heap (horse-gallop 180 -> 204 MB, 1.08M faces unchanged).

numpy's transparent huge pages are switched off too (:func:`numpy_hugepages_off`): numpy asks
the kernel for 2 MiB pages (``madvise(MADV_HUGEPAGE)``) on every array above 4 MiB, and on this
project's VMs a fresh huge page is what the kernel (and the host below it) is slowest to hand out.
Measured on the 1.08M-face horse (49 frames, the shared 2-core VM, alternating runs): 40.5 and
43.6 s end to end with numpy's huge pages off against 67.1 and 72.1 s with them on, system time
4-8 s against 31-33 s; reading the 635 MB ``.npz`` alone 1.0 s every time against 0.8-4.8 s.

Library code never calls this: the allocator belongs to whoever owns the process.
"""

from __future__ import annotations

import logging
import sys

log = logging.getLogger(__name__)

#: glibc's ``mallopt`` parameter numbers (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: ``DEFAULT_MMAP_THRESHOLD_MAX`` on 64-bit glibc: the most the adaptive rule raises the threshold to.
MMAP_THRESHOLD = 32 << 20
#: The adaptive rule keeps the trim threshold at twice the mmap threshold.
TRIM_THRESHOLD = 2 * MMAP_THRESHOLD


def tune_allocator() -> bool:
    """Fix glibc's mmap and trim thresholds at their adaptive ceilings; True if applied.

    On Linux numpy's huge pages are switched off first (:func:`numpy_hugepages_off`). Returns
    False (and changes no threshold) where the C library is not glibc or has no ``mallopt``.
    """
    if not sys.platform.startswith("linux"):
        return False
    numpy_hugepages_off()
    import ctypes

    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
        # gnu_get_libc_version exists in glibc only: musl's mallopt is a no-op stub.
        libc.gnu_get_libc_version
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    log.debug("malloc thresholds %s (mmap %d, trim %d)", "set" if ok else "refused", MMAP_THRESHOLD, TRIM_THRESHOLD)
    return ok


def numpy_hugepages_off() -> bool:
    """Stop numpy asking for transparent huge pages for its arrays; True if numpy had been asking.

    The same switch as ``NUMPY_MADVISE_HUGEPAGE=0`` in the environment, which numpy reads only
    when it is imported (here it usually already is). The switch is private to numpy (in
    ``numpy._core`` from numpy 2, ``numpy.core`` before): where a numpy has neither, nothing changes.
    """
    import numpy as np

    core = getattr(np, "_core", None) or getattr(np, "core", None)
    switch = getattr(getattr(core, "multiarray", None), "_set_madvise_hugepage", None)
    return bool(switch(False)) if switch is not None else False
