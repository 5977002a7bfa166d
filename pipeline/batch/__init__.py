"""``nearrigid batch``: segment many animations, resumably, one failure never stopping the rest.

Items
-----
An input is an animation in any form ``nearrigid segment`` reads (a folder of per-frame meshes,
an ``.npz``, a quoted glob, a ``.pc2`` next to its mesh) or a folder tree searched for them
(:func:`find_animations`). A TOML manifest (:func:`read_manifest`) lists inputs with per-item
parameters over shared ``[defaults]``. Each item ``<name>`` gets ``OUTROOT/<name>/`` holding
exactly what ``segment`` writes: :func:`run_item` calls the same ``read_animation`` ->
``segment_animation`` -> ``write_results`` (atomic folder swap), adding a ``"batch"`` entry to
``report.json``.

Resume
------
An item's hash (:func:`item_hash`) is the sha256 of its input files' names and bytes (streamed;
for a folder every mesh file in natural order, the reference pose included), of the canonical JSON
of its parameters and of the nearrigid version. An item whose ``report.json`` records the same
hash and whose listed output files all exist is skipped; anything else is (re)computed. Thanks to
``write_results`` an item folder is either complete or absent, so a killed run is resumed by
running it again: unfinished items are redone, finished ones skipped.

Execution
---------
Locally a ``spawn`` process pool of ``jobs`` workers, each with its BLAS/OpenMP thread count set
in the environment before the worker imports numpy (``cpus // jobs`` threads, at least 1, unless
the variable is already set), SIGINT ignored (the parent decides), SIGTERM turned into a clean exit
(the item's temporary folder is removed) and, on Linux, killed when the parent dies. A worker that
dies (segfault, out of memory) breaks the pool: the items that were running are then rerun one at a
time in their own pool, so only the culprit is recorded as failed, and the batch goes on. With a
Dask scheduler address the same :func:`run_item` tasks go to a ``dask.distributed`` cluster (the
input and output folders must be visible to the workers under the same paths); a task whose worker
keeps dying ends as ``KilledWorker`` and is recorded as failed.

Every item ends ``done``, ``skipped`` or ``failed`` (or, on Ctrl-C, ``interrupted`` / ``pending``),
listed in ``OUTROOT/batch-summary.json`` (:func:`run_batch`).

Modules
-------
This one is the entry: :func:`run_batch` and the command line (:func:`setup`, :func:`run`); the
names below are importable from it. :mod:`pipeline.batch.find` finds animations in folder trees;
:mod:`pipeline.batch.items` holds parameters, the manifest and :func:`collect_items`;
:mod:`pipeline.batch.resume` the hashes and :func:`plan`; :mod:`pipeline.batch.task` the worker's
:func:`run_item`; :mod:`pipeline.batch.executors` the process pool and Dask; :mod:`pipeline.batch.summary`
the progress, ``batch-summary.json`` and the final table. They import only the standard library at
import time (the CLI builds its parser from :func:`setup`); numpy, the pipeline and dask are
imported where they are used.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import logging
import sys
from pathlib import Path
from typing import Callable, Sequence

from .executors import _cpus, _run_dask, _run_here, _run_local, worker_threads
from .find import MESH_EXTENSIONS, find_animations
from .items import MANIFEST_EXAMPLE, BatchItem, collect_items, make_params, read_manifest
from .lock import LOCK_NAME, outroot_lock
from .resume import (HASH_VERSION, code_fingerprint, item_files, item_hash, item_sources, nearrigid_version, params_json,
                     plan)
from .summary import SUMMARY_NAME, SUMMARY_VERSION, BatchSummary, _Tracker, describe, exit_code_of, summary_table
from .task import THREAD_VARIABLES, ItemTask, _failed, classify_error, run_item

__all__ = ["HASH_VERSION", "MANIFEST_EXAMPLE", "MESH_EXTENSIONS", "SUMMARY_NAME", "SUMMARY_VERSION",
           "THREAD_VARIABLES", "BatchItem", "BatchSummary", "ItemTask", "classify_error", "collect_items",
           "code_fingerprint", "describe", "find_animations", "item_files", "item_hash", "make_params", "nearrigid_version",
           "params_json", "plan", "read_manifest", "run_batch", "run_item", "summary_table", "worker_threads",
           "EPILOG", "LOCK_NAME", "exit_code_of", "outroot_lock", "setup", "run"]

log = logging.getLogger(__name__)


# ============================================================================== the batch


def _planned_tasks(items: list, outroot: Path, force: bool, tracker, command) -> list:
    """The :class:`ItemTask` of every item :func:`plan` says to run; skipped and failed ones go to ``tracker``."""
    by_name = {it.name: it for it in items}
    tasks = []
    for entry in plan(items, outroot, force):
        it = by_name[entry["name"]]
        base = {"name": it.name, "hash": (entry.get("hashes") or {}).get("hash")}
        if entry["action"] == "skip":
            rep = entry["report"]
            tracker.finished({**base, "status": "skipped", "n_parts": rep.get("n_parts"),
                              "rigidity_error": rep.get("rigidity_error"), "created": rep.get("created")},
                             computed=False, announce=False)
        elif entry["action"] == "fail":
            tracker.finished({**_failed(it.name, entry["error_kind"], entry["error"]), **base}, computed=False)
        else:
            tracker.outcomes[it.name] = {**base, "status": "pending", "reason": entry["reason"]}
            batch = {"name": it.name, **entry["hashes"], "inputs": list(it.inputs), "reference": it.reference,
                     "sources": item_sources(it), "run_id": tracker.meta["run_id"], "part_meshes": it.part_meshes,
                     "nearrigid": nearrigid_version()}
            if it.export:
                batch["export"] = list(it.export)
            tasks.append(ItemTask(name=it.name, inputs=it.inputs, reference=it.reference, params=it.params,
                                  part_meshes=it.part_meshes, outdir=str(outroot / it.name), batch=batch,
                                  command=tuple(command), export=it.export))
    return tasks


def run_batch(items: Sequence[BatchItem], outroot, jobs: int | None = None, scheduler: str | None = None,
              force: bool = False, quiet: bool = False, stream=None, command: Sequence[str] = (),
              _task: Callable | None = None, wait: bool = False) -> BatchSummary:
    """Compute every item that is not already done; write ``OUTROOT/batch-summary.json``.

    Parameters
    ----------
    items : sequence of BatchItem
        From :func:`collect_items`.
    outroot : str or os.PathLike
        Created if needed; item ``name`` goes to ``outroot/name``.
    jobs : int, optional
        Local worker processes (default: every usable CPU); ``0`` runs the items in this
        process one after another (debugging: no isolation from hard crashes). Ignored with
        ``scheduler``.
    scheduler : str, optional
        A Dask scheduler address (``tcp://host:port``): run the items there instead.
    force : bool
        Recompute items whose results are up to date.
    quiet : bool
        No progress bar and no per-item lines.
    stream : file object, optional
        Where progress goes (default ``sys.stderr``).
    command : sequence of str
        The command line, recorded in every report and the summary.
    wait : bool
        Wait for another batch writing ``outroot`` instead of refusing (:mod:`pipeline.batch.lock`).

    Returns
    -------
    BatchSummary
        ``exit_code`` 0 when every item is done or skipped, else the worst failure's
        (:data:`pipeline.segment_job.EXIT_CODES`: internal 1, environment 3, input 2).

    Raises
    ------
    pipeline.errors.InputError
        ``outroot`` is not a folder; the scheduler cannot be reached.
    OSError
        Another batch holds ``outroot`` (``BlockingIOError``); ``batch-summary.json`` could not
        be written (a full disk: no summary of an earlier run is left to be mistaken for this one's).
    KeyboardInterrupt
        After stopping the workers (their items' temporary folders removed) and writing the
        summary with ``interrupted`` and ``pending`` items; a rerun redoes exactly those.
    """
    from ..errors import InputError

    outroot = Path(outroot)
    if outroot.exists() and not outroot.is_dir():
        raise InputError(outroot, "exists and is not a folder")
    try:
        outroot.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # no permission, a read-only or full disk: the environment's, naming the folder
        raise OSError(exc.errno, f"cannot create the output folder ({exc.strerror or exc})", str(outroot)) from None
    items = list(items)
    jobs = _cpus() if jobs is None else int(jobs)
    if jobs < 0:
        raise InputError("--jobs", f"expected 0 or more workers, got {jobs}")
    with outroot_lock(outroot, wait=wait):
        return _run_locked(items, outroot, jobs, scheduler, force, quiet, stream, command, _task)


def _run_locked(items, outroot, jobs, scheduler, force, quiet, stream, command, _task) -> BatchSummary:
    """:func:`run_batch` once ``outroot``'s lock is held."""
    import secrets

    from ..report import machine_info, package_versions

    backend = ({"kind": "dask", "scheduler": scheduler} if scheduler else
               {"kind": "in-process"} if jobs == 0 else
               {"kind": "local", "jobs": jobs, "threads_per_worker": worker_threads(jobs)})
    meta = {"run_id": secrets.token_hex(8),
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), "outroot": str(outroot),
            "command": list(command), "backend": backend, "nearrigid": nearrigid_version(),
            "versions": package_versions(), "machine": machine_info()}
    tracker = _Tracker(items, outroot, meta, quiet, stream)

    tasks = _planned_tasks(items, outroot, force, tracker, command)
    skipped = tracker.counts()["skipped"]
    if skipped:
        tracker.line(f"{skipped} of {len(items)} items unchanged since their last run: skipped")
    tracker.save(strict=True)  # this run's summary from the start, or an environment error before computing
    tracker.start_computing(len(tasks))
    tracker.tick(force=True)
    try:
        if tasks:
            if scheduler:
                tracker.meta["backend"] = _run_dask(tasks, scheduler, tracker, _task)
            elif jobs == 0:
                _run_here(tasks, tracker, _task)
            else:
                _run_local(tasks, jobs, tracker, _task)
    except BaseException as exc:
        for name in list(tracker.running):
            tracker.outcomes[name] = {**tracker.outcomes.get(name, {}), "name": name, "status": "interrupted"}
        tracker.running.clear()
        tracker.close()
        if isinstance(exc, KeyboardInterrupt) and not quiet:
            c = tracker.counts()
            print(f"nearrigid: batch interrupted: {c['done']} done, {c['interrupted']} interrupted, {c['pending']} "
                  f"not started; run the same command again to resume", file=tracker.stream)
        raise
    tracker.close(strict=True)
    return BatchSummary(outroot / SUMMARY_NAME, tracker.summary())


# ============================================================================== command line

EPILOG = f"""\
examples:
  nearrigid batch ../shared/data -o out/all
      every animation under ../shared/data (folders of frames, .npz, .pc2 + mesh), one result
      folder each: out/all/horse-gallop/, out/all/lion-poses/ ... (names: the path under the
      searched folder joined by __); run it again and only new or changed items are computed
  nearrigid batch a.npz b.npz frames/ -o out --jobs 2 --gamma 0.2
      three animations on two worker processes, one parameter changed for all
  nearrigid batch --manifest batch.toml -o out
      inputs and per-item parameters from a TOML file (see below)
  nearrigid batch ../shared/data -o out --scheduler tcp://scheduler:8786
      run the same items on a Dask cluster (pip install 'nearrigid[cluster]'; the workers must
      see the input and output folders under the same paths)

manifest (TOML; parameters: the segment options' names with underscores, plus band_width,
fine_band, n_landmarks, max_features, smooth, simplify, refine, method, parts, max_error,
parts_band_factor, part_meshes, and the refinement's lam, deformation_weight, reach, max_iterations,
max_sweeps, part_cost; precedence: built-in
defaults < [defaults] < command-line options < the item's own values):
{MANIFEST_EXAMPLE}
resume: an item whose OUTROOT/<name>/report.json records the same hash of its input files,
parameters and nearrigid version is skipped; a changed input or parameter recomputes it. Ctrl-C
or a killed run leaves no half-written item folder; run the same command again to resume.

outputs: OUTROOT/<name>/ exactly as `nearrigid segment` writes it (report.json gains a "batch"
entry), and OUTROOT/{SUMMARY_NAME} listing every item's status, error and timing (with the
traceback of an internal error).

exit status: 0 every item done or unchanged; else the worst failure's: 1 an internal error, 3 the
environment (a full disk, no permission, OUTROOT locked by another batch: naming the path), 2 bad
input or arguments; 130 interrupted. --dry-run exits the same way for the items that would fail.

one batch at a time per OUTROOT (a lock file, OUTROOT/{LOCK_NAME}): a second one refuses in one
line, or waits with --wait. An item folder is replaced only if nearrigid wrote it for the same
input (its .nearrigid-result marker, every file listed in report.json); a folder holding other
files, or another input's results of the same name, fails the item and is left untouched.
"""


def setup(p: argparse.ArgumentParser) -> None:
    """Arguments of ``nearrigid batch``."""
    from ..options import DEFAULT as d
    from ..options import add_export_options, add_part_count_options, add_refinement_options, finite_float, integer, worker_count

    p.add_argument("input", nargs="*", metavar="INPUT",
                   help="an animation (anything `nearrigid segment` reads) or a folder tree searched for them")
    p.add_argument("-o", "--output", required=True, metavar="OUTROOT", help="one result folder per item goes here")
    p.add_argument("--manifest", metavar="FILE", help="TOML file listing inputs with per-item parameters (see below)")
    p.add_argument("-j", "--jobs", type=worker_count, metavar="N",
                   help=f"worker processes (default: all {_cpus()} usable CPUs); 0 runs the items in this process "
                        f"(debugging)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run on a Dask distributed cluster, e.g. tcp://host:8786")
    p.add_argument("--force", action="store_true", help="recompute every item, even those that are up to date")
    p.add_argument("--dry-run", action="store_true", help="list the items and what would be done, compute nothing "
                                                          "(exit status: as the run would end for items that would fail)")
    p.add_argument("--wait", action="store_true", help="wait for another batch writing into OUTROOT instead of "
                                                       "refusing")
    p.add_argument("--part-meshes", action="store_true", help="also write parts/part_XX.ply for every item")
    add_export_options(p, "also write OUTROOT/<name>/animation.glb|.usd|.fbx and animation.FORMAT.export.json for every item (as segment --export)")
    g = p.add_argument_group("parameters for every item (as in `nearrigid segment`)")
    g.add_argument("--target-faces", type=integer, metavar="N", help=f"coarse face count (default {d['target_faces']})")
    g.add_argument("--no-simplify", action="store_true", help="segment the original meshes directly (slow)")
    g.add_argument("--no-refine", action="store_true", help="keep the propagated boundaries")
    add_part_count_options(g)
    add_refinement_options(g)
    for name in ("delta", "epsilon", "gamma", "alpha", "stop_area"):
        g.add_argument(f"--{name.replace('_', '-')}", type=finite_float, metavar="X", dest=name,
                       help=f"see `nearrigid segment --help` (default {d[name]})")


def _overrides(args: argparse.Namespace) -> dict:
    out = {k: getattr(args, k) for k in ("target_faces", "delta", "epsilon", "gamma", "alpha", "stop_area", "lam")
           if getattr(args, k, None) is not None}
    if args.no_simplify:
        out["simplify"] = False
    if args.no_refine:
        out["refine"] = False
    if args.part_meshes:
        out["part_meshes"] = True
    for k in ("method", "parts", "max_error"):
        if getattr(args, k, None) is not None:
            out[k] = getattr(args, k)
    return out


def run(args: argparse.Namespace) -> int:
    """``nearrigid batch``: collect, plan, run, print the table; the exit code of :class:`BatchSummary`."""
    from ..errors import InputError

    if not args.input and not args.manifest:
        raise InputError("batch", "no inputs: give animations or folders, or --manifest FILE")
    if args.scheduler and args.jobs is not None:
        log.warning("--jobs is ignored with --scheduler (the cluster's workers run the items)")
    if args.export:
        from ..export_job import check_export

        check_export(args.export, args.fps)
    items = collect_items(args.input, manifest=args.manifest, overrides=_overrides(args), outroot=args.output)
    if not items:
        raise InputError(args.manifest or "batch", "no items to run")
    if args.export:
        import dataclasses

        items = [dataclasses.replace(it, export=(args.export, args.skin, float(args.fps))) for it in items]
    command = ["nearrigid", *getattr(args, "argv", ["batch"])]
    if args.dry_run:
        entries = plan(items, args.output, args.force)
        w = max(len(it.name) for it in items)
        for it, e in zip(items, entries):
            what = {"skip": "skip (unchanged)", "run": f"run ({e.get('reason')})",
                    "fail": f"fail: {e.get('error')}"}[e["action"]]
            print(f"{it.name:<{w}}  {what:<28} {' '.join(it.inputs)}")
        failing = [e for e in entries if e["action"] == "fail"]
        for e in failing:
            print(f"nearrigid: error: {e['name']}: {e.get('error')}", file=sys.stderr)
        return exit_code_of(e.get("error_kind") for e in failing)
    summary = run_batch(items, args.output, jobs=args.jobs, scheduler=args.scheduler, force=args.force,
                        quiet=args.quiet, command=command, wait=args.wait)
    if args.quiet:
        for o in summary.items:
            if o["status"] == "failed":
                print(f"nearrigid: error: {o['name']}: {o.get('error')}", file=sys.stderr)
    else:
        print(summary_table(summary.summary))
    return summary.exit_code
