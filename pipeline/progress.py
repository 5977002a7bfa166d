"""Progress on stderr for the command line: one log line per stage, a bar for per-frame loops.

:func:`stage_progress` builds the ``progress`` argument of :func:`pipeline.run.segment_animation`
(``progress(stage) -> callable(i, n) or None``); the same object, called with a stage name, also
serves :func:`pipeline.io.readers.read_animation` through :meth:`StageProgress.bar`. Bars are
:func:`pipeline.io.readers.stderr_progress`: redrawn in place on a terminal, only the final line
otherwise (logs and CI output stay short). No dependency beyond the standard library.
"""

from __future__ import annotations

import logging
import sys
import time
from typing import Callable

from .io.readers import stderr_progress

log = logging.getLogger("nearrigid.cli")

Bar = Callable[[int, int], None]


class StageProgress:
    """``progress(stage)``: log that ``stage`` starts and return a bar for it (``None`` if quiet).

    Parameters
    ----------
    quiet : bool
        No bars; stage lines are still logged, at INFO (the CLI shows INFO only without
        ``--quiet``).
    stream : file object, optional
        Where bars are drawn; default ``sys.stderr`` at the time of each call (so a test's
        captured stderr is honoured).

    Attributes
    ----------
    stages : list of (str, float)
        Every stage started so far and the ``time.perf_counter()`` when it started.

    Notes
    -----
    A stage ends when the next one starts; its duration is logged at DEBUG. The bar of a stage
    that reports no per-frame progress is simply never drawn.
    """

    def __init__(self, quiet: bool = False, stream=None):
        self.quiet = bool(quiet)
        self._stream = stream
        self.stages: list[tuple[str, float]] = []

    def __call__(self, stage: str) -> Bar | None:
        now = time.perf_counter()
        if self.stages:
            prev, t0 = self.stages[-1]
            log.debug("%s took %.2f s", prev, now - t0)
        self.stages.append((str(stage), now))
        log.info("%s ...", stage)
        return self.bar(stage)

    def bar(self, label: str) -> Bar | None:
        """A ``callable(i, n)`` drawing ``label [#####.....] i/n`` on stderr, or ``None`` if quiet."""
        if self.quiet:
            return None
        stream = self._stream if self._stream is not None else sys.stderr
        return stderr_progress(str(label), stream=stream)


def stage_progress(quiet: bool = False, stream=None) -> StageProgress:
    """The CLI's progress factory; see :class:`StageProgress`."""
    return StageProgress(quiet=quiet, stream=stream)
