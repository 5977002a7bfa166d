"""OpenBLAS's idle worker threads in a process that is ours (the CLI and the processes it starts): asleep at once, not spinning.

numpy and scipy each load an OpenBLAS with its own pool of worker threads. An idle worker
busy-waits for ``2^OPENBLAS_THREAD_TIMEOUT`` CPU cycles before it sleeps (default 2^28, about
0.1 s), when its pool starts (at import) and after every threaded call; on a 2-core machine that
spin is CPU time taken from the run's own thread. The variable is read once, when each library
loads, so it has to be in the environment before numpy is imported; child processes (forked
readers, batch workers) inherit it. Measured on horse-gallop from its OBJ folder (the shared
2-core VM, alternating runs): the imports alone 0.25-0.32 s CPU with a timeout of 2^4 cycles
against 0.34-0.42 s with the default, the whole command 2.1-2.3 s against 2.3-2.6 s. The
thread count, and so every result, is unchanged: only idle workers stop spinning sooner, and a
threaded call on a large mesh wakes them (microseconds against the call's milliseconds).

Library code never calls this: the threads belong to whoever owns the process. A value already
in the environment is kept.
"""

from __future__ import annotations

import os
import sys

#: Exponent of the cycles an idle OpenBLAS worker spins before sleeping: OpenBLAS's minimum (its default is 28).
THREAD_TIMEOUT = 4


def blas_threads_sleep() -> bool:
    """Set ``OPENBLAS_THREAD_TIMEOUT`` (unless already set) for this process and its children.

    Returns True if numpy is not imported yet, so that its OpenBLAS, loading later, reads it
    (scipy's loads later still).
    """
    os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", str(THREAD_TIMEOUT))
    return "numpy" not in sys.modules
