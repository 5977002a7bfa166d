"""One item of a batch as a worker computes it: :class:`ItemTask` in, an outcome dict out.

:func:`run_item` is what the local pool and Dask run (picklable by its qualified name): the same
``read_animation`` -> ``segment_animation`` -> ``write_results`` as ``nearrigid segment``, every
exception turned into a ``failed`` outcome by :func:`classify_error`. Standard library only at
import time.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import time
import traceback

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


def _one_line(text) -> str:
    return " ".join(str(text).split())


def classify_error(exc: BaseException, source: str = "") -> tuple[str, str]:
    """``(kind, message)`` of an item's exception: ``"input"`` for bad files, arrays, parameters,
    simplification and file-system errors (``segment`` exits 2 on those), ``"internal"`` else."""
    import nearrigid

    from ..coarse import SimplificationError
    from ..errors import InputError

    if isinstance(exc, SimplificationError):
        return "input", _one_line(f"{source}: simplification failed: {exc}")
    if isinstance(exc, InputError):
        return "input", _one_line(exc)
    if isinstance(exc, nearrigid.InputError):
        msg = _one_line(exc)
        return "input", msg if not source or msg.startswith(source) else f"{source}: {msg}"
    if isinstance(exc, OSError):
        if exc.filename is not None:
            return "input", _one_line(f"{exc.filename}: {exc.strerror or exc}")
        return "input", _one_line(exc) or type(exc).__name__
    if isinstance(exc, MemoryError):
        return "internal", "out of memory"
    return "internal", _one_line(f"{type(exc).__name__}: {exc}")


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
        ``error_kind`` (``"input"`` / ``"internal"``), ``error`` (one line) and, for internal
        errors, ``traceback``. Exceptions never escape (``KeyboardInterrupt`` / ``SystemExit`` do,
        after ``write_results`` has removed its temporary folder).
    """
    t0 = time.perf_counter()
    out = {"name": task.name, "status": "failed", "worker": _worker_info()}
    source = str(task.inputs[0])
    try:
        from ..io.outputs import write_results
        from ..io.readers import read_animation
        from ..run import segment_animation

        read_arg = task.inputs[0] if len(task.inputs) == 1 else list(task.inputs)
        anim = read_animation(read_arg, reference=task.reference)
        source = anim.source
        t_read = time.perf_counter() - t0
        result = segment_animation(anim, task.params)
        inputs = list(task.inputs) + ([task.reference] if task.reference else [])
        also = None
        if task.export:
            from ..export_job import export_into_results

            fmt, skin, fps = task.export
            also = export_into_results(anim, skin, fps, fmt=fmt)
        write_results(task.outdir, anim, result, task.params, part_meshes=task.part_meshes, force=True, inputs=inputs,
                      extra_report={"timings": {"read": t_read}, "command": list(task.command),
                                    "batch": dict(task.batch)}, also=also)
        out.update(status="done", n_parts=int(result.n_parts), rigidity_error=float(result.rigidity.overall))
    except Exception as exc:
        kind, message = classify_error(exc, source)
        out.update(error_kind=kind, error=message)
        if kind == "internal":
            out["traceback"] = "".join(traceback.format_exception(exc))
    out["seconds"] = time.perf_counter() - t0
    return out


def _failed(name: str, kind: str, message: str, **extra) -> dict:
    return {"name": name, "status": "failed", "error_kind": kind, "error": message, **extra}
