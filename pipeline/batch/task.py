"""One item of a batch as a worker computes it: :class:`ItemTask` in, an outcome dict out.

:func:`run_item` is what the local pool and Dask run (picklable by its qualified name): the same
segment job as ``nearrigid segment`` (:func:`pipeline.segment_job.run_segment_job`), every
exception turned into a ``failed`` outcome by the same :func:`pipeline.segment_job.classify_error`.
Standard library only at import time.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import time
import traceback

from ..segment_job import classify_error  # noqa: F401 (pipeline.batch exports it)

#: Environment variables that size the thread pools of BLAS / OpenMP in a worker.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
                    "NUMEXPR_NUM_THREADS")


@dataclasses.dataclass(frozen=True)
class ItemTask:
    """What a worker needs to compute one item (picklable)."""

    name: str
    inputs: tuple
    reference: str | None
    params: object
    part_meshes: bool
    outdir: str
    batch: dict  # recorded in report.json: name, hashes, inputs
    command: tuple = ()
    export: tuple | None = None  # (format, skin, fps): format glb, usd or fbx


def _worker_info() -> dict:
    return {"host": socket.gethostname(), "pid": os.getpid(),
            "threads": {v: os.environ.get(v) for v in THREAD_VARIABLES[:3]}}


def run_item(task: ItemTask) -> dict:
    """Compute one item: read, segment, write ``task.outdir`` exactly as ``nearrigid segment``.

    Parameters
    ----------
    task : ItemTask

    Returns
    -------
    dict
        The item's outcome (JSON-ready): ``name``, ``status`` (``"done"`` or ``"failed"``),
        ``seconds``, ``worker``; when done ``n_parts`` and ``rigidity_error``; when failed
        ``error_kind`` (``"input"`` / ``"environment"`` / ``"internal"``), ``error`` (one line) and, for internal
        errors, ``traceback``. Exceptions never escape (``KeyboardInterrupt`` / ``SystemExit`` do,
        after ``write_results`` has removed its temporary folder).
    """
    t0 = time.perf_counter()
    out = {"name": task.name, "status": "failed", "worker": _worker_info()}
    source = str(task.inputs[0])
    try:
        from ..segment_job import SegmentJob, run_segment_job

        job = SegmentJob(inputs=tuple(task.inputs), reference=task.reference, params=task.params, outdir=task.outdir,
                         force=True, part_meshes=task.part_meshes, export=task.export,
                         extra_report={"command": list(task.command), "batch": dict(task.batch)})
        done = run_segment_job(job)
        out.update(status="done", n_parts=int(done.result.n_parts), rigidity_error=float(done.result.rigidity.overall))
    except Exception as exc:
        kind, message = classify_error(exc, source)
        out.update(error_kind=kind, error=message)
        if kind == "internal":
            out["traceback"] = "".join(traceback.format_exception(exc))
    out["seconds"] = time.perf_counter() - t0
    return out


def _failed(name: str, kind: str, message: str, **extra) -> dict:
    return {"name": name, "status": "failed", "error_kind": kind, "error": message, **extra}
