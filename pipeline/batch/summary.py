"""Outcomes of a batch: the progress bar and per-item lines, ``batch-summary.json``, the final table.

:class:`_Tracker` records every item's outcome as it arrives, draws one progress bar on a
terminal, prints a line per finished item and saves the summary file every few seconds;
:class:`BatchSummary` is what ``run_batch`` returns (with the exit code); :func:`summary_table`
is what ``nearrigid batch`` prints at the end. Standard library only at import time.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import logging
import sys
import time
from pathlib import Path

log = logging.getLogger(__name__)

SUMMARY_NAME = "batch-summary.json"
SUMMARY_VERSION = 1


def _fmt_seconds(s: float) -> str:
    s = max(0, int(round(s)))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


class _Tracker:
    """Outcomes of a running batch: one progress bar on stderr, a line per finished item, the summary file."""

    def __init__(self, items, outroot: Path, meta: dict, quiet: bool, stream=None, save_interval: float = 2.0):
        self.items = list(items)
        self.outroot = outroot
        self.meta = meta
        self.quiet = quiet
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.outcomes: dict[str, dict] = {}
        self.running: set = set()
        self.t_start = time.monotonic()
        self.t_compute: float | None = None
        self.to_compute = 0
        self.computed = 0
        self.save_interval = save_interval
        self._saved = 0.0
        self._recovered = False
        self._bar_drawn = False
        self._drawn_at = 0.0

    # --------------------------------------------------------------- counts and drawing
    def counts(self) -> dict:
        c = {"total": len(self.items), "done": 0, "skipped": 0, "failed": 0, "interrupted": 0, "pending": 0}
        for o in self.outcomes.values():
            c[o["status"]] = c.get(o["status"], 0) + 1
        c["pending"] += len(self.items) - len(self.outcomes)
        return c

    def _bar_text(self) -> str:
        c = self.counts()
        finished = c["done"] + c["skipped"] + c["failed"]
        width = 24
        filled = int(width * finished / max(1, c["total"]))
        left = c["total"] - finished
        eta = "--"
        if self.computed and self.t_compute is not None:
            rate = (time.monotonic() - self.t_compute) / self.computed
            eta = _fmt_seconds(rate * max(0, self.to_compute - self.computed))
        elif left == 0:
            eta = "0s"
        skipped = f" ({c['skipped']} unchanged)" if c["skipped"] else ""
        return (f"batch [{'#' * filled}{'.' * (width - filled)}] {finished}/{c['total']}: "
                f"{c['done'] + c['skipped']} done{skipped}, {c['failed']} failed, {left} left, ETA {eta}")

    def _clear(self):
        if self._bar_drawn:
            self.stream.write("\r\x1b[K")
            self._bar_drawn = False

    def tick(self, force: bool = False):
        now = time.monotonic()
        if not self.quiet and self.tty and (force or now - self._drawn_at >= 0.5):
            self._clear()
            self.stream.write(self._bar_text())
            self.stream.flush()
            self._bar_drawn = True
            self._drawn_at = now
        if now - self._saved >= self.save_interval:
            self.save()

    def line(self, text: str):
        if self.quiet:
            return
        self._clear()
        self.stream.write(text + "\n")
        self.stream.flush()
        self.tick(force=True)

    # --------------------------------------------------------------- events
    def start_computing(self, n: int):
        self.to_compute = n
        self.t_compute = time.monotonic()

    def finished(self, outcome: dict, computed: bool = True, announce: bool = True):
        """Record an item's outcome; ``computed`` when a worker ran it (for the ETA)."""
        name = outcome["name"]
        self.running.discard(name)
        self.outcomes[name] = {**self.outcomes.get(name, {}), **outcome}
        self.computed += bool(computed)
        if announce:
            c = self.counts()
            k = c["done"] + c["skipped"] + c["failed"]
            self.line(f"[{k}/{c['total']}] {describe(self.outcomes[name])}")
        self.tick()

    def close(self, strict: bool = False):
        if self.tty and not self.quiet:
            self._clear()
            self.stream.write(self._bar_text() + "\n")
            self.stream.flush()
        self.save(strict=strict)

    # --------------------------------------------------------------- summary
    def summary(self) -> dict:
        elapsed = time.monotonic() - self.t_start
        compute = time.monotonic() - self.t_compute if self.t_compute is not None else 0.0
        c = self.counts()
        items = []
        for it in self.items:
            o = dict(self.outcomes.get(it.name) or {"name": it.name, "status": "pending"})
            o.setdefault("inputs", list(it.inputs))
            o.setdefault("reference", it.reference)
            o.setdefault("outdir", str(self.outroot / it.name))
            items.append(o)
        return {
            "summary_version": SUMMARY_VERSION,
            "tool": "nearrigid batch",
            **self.meta,
            "updated": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "counts": c,
            "seconds": elapsed,
            "compute_seconds": compute,
            "animations_per_minute": (60.0 * c["done"] / compute) if c["done"] and compute > 0 else None,
            "items": items,
        }

    def save(self, strict: bool = False):
        """Write ``batch-summary.json``; a failure is a warning, or with ``strict`` (the first and
        the last save) removes the stale summary and raises, naming the path (an environment error)."""
        from ..io.atomic import recover
        from ..io.writers import write_json

        self._saved = time.monotonic()
        path = self.outroot / SUMMARY_NAME
        try:
            if not self._recovered:  # a killed batch may have left batch-summary.json.tmp-* behind
                self._recovered = True
                recover(path)
            write_json(path, self.summary())
        except OSError as exc:
            if not strict:
                log.warning("could not write %s (%s)", path, exc.strerror or exc)
                return
            _drop_stale_summary(path)
            raise OSError(exc.errno, f"{exc.strerror or exc} (the batch summary could not be written; no earlier "
                                     f"run's summary is left in its place)", str(path)) from None


def _drop_stale_summary(path: Path) -> None:
    """Remove ``batch-summary.json`` if nearrigid wrote it, so no earlier statuses pass for this run's."""
    import json

    try:
        if json.loads(path.read_text(encoding="utf-8")).get("tool") == "nearrigid batch":
            path.unlink()
    except (OSError, ValueError, AttributeError):
        pass


def describe(o: dict) -> str:
    """One line for a finished item."""
    st = o["status"]
    if st == "done":
        return f"done     {o['name']}: {o.get('n_parts')} parts, rigidity error {o.get('rigidity_error', 0):.3f}, " \
               f"{o.get('seconds', 0):.1f} s" + (f" ({o['reason']})" if o.get("reason") not in (None, "new") else "")
    if st == "skipped":
        return f"skipped  {o['name']}: unchanged"
    if st == "failed":
        return f"FAILED   {o['name']}: {o.get('error')}"
    return f"{st:<8} {o['name']}"


@dataclasses.dataclass
class BatchSummary:
    """What :func:`run_batch` returns: ``summary`` is the content of ``batch-summary.json``."""

    path: Path
    summary: dict

    @property
    def items(self) -> list[dict]:
        return self.summary["items"]

    @property
    def counts(self) -> dict:
        return self.summary["counts"]

    @property
    def exit_code(self) -> int:
        """0 all done or skipped; else the exit status of the worst failure: internal 1, environment 3, input 2."""
        return exit_code_of(o.get("error_kind") for o in self.items if o["status"] == "failed")


def exit_code_of(kinds) -> int:
    """0 for no failures, else :data:`pipeline.segment_job.EXIT_CODES` of the worst kind (internal,
    environment, input)."""
    from ..segment_job import EXIT_CODES

    kinds = set(kinds)
    for kind in ("internal", "environment", "input"):
        if kind in kinds:
            return EXIT_CODES[kind]
    return EXIT_CODES["internal"] if kinds else 0


def summary_table(summary: dict, max_rows: int = 40) -> str:
    """The short table ``nearrigid batch`` prints at the end: items (all, or the failed ones when
    there are more than ``max_rows``) and one line of counts and throughput."""
    items = summary["items"]
    rows = items if len(items) <= max_rows else [o for o in items if o["status"] not in ("done", "skipped")]
    lines = []
    if rows:
        w = max(4, max(len(o["name"]) for o in rows))
        lines.append(f"{'item':<{w}}  {'status':<11} {'parts':>5}  {'rigidity':>8}  {'seconds':>7}  note")
        for o in rows:
            parts = "" if o.get("n_parts") is None else str(o["n_parts"])
            rig = "" if o.get("rigidity_error") is None else f"{o['rigidity_error']:.3f}"
            sec = "" if o["status"] != "done" or o.get("seconds") is None else f"{o['seconds']:.1f}"
            reason = o.get("reason") if o["status"] == "done" and o.get("reason") != "new" else None
            note = o.get("error") or reason or ("unchanged" if o["status"] == "skipped" else "")
            if len(note) > 100:
                note = note[:97] + "..."
            lines.append(f"{o['name']:<{w}}  {o['status']:<11} {parts:>5}  {rig:>8}  {sec:>7}  {note}".rstrip())
    c = summary["counts"]
    rate = summary.get("animations_per_minute")
    extra = [f"{c[k]} {k}" for k in ("interrupted", "pending") if c.get(k)]
    lines.append(
        f"{c['total']} items: {c['done']} done, {c['skipped']} skipped (unchanged), {c['failed']} failed"
        + ("".join(f", {e}" for e in extra))
        + f" in {_fmt_seconds(summary['seconds'])}"
        + (f" ({rate:.2f} animations/minute)" if rate else "")
        + f"; summary in {Path(summary['outroot']) / SUMMARY_NAME}")
    return "\n".join(lines)
