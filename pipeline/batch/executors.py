"""Running the tasks of a batch: a ``spawn`` process pool, this process, or a Dask cluster.

Local workers get their BLAS / OpenMP thread count in the environment before they import numpy
(``cpus // jobs``, at least 1, unless already set), ignore SIGINT (the parent decides), turn
SIGTERM into a clean exit and, on Linux, die with the parent. A worker that dies breaks the pool:
the items that were running are rerun one at a time in their own pool, so only the culprit is
recorded as failed. On Dask a task whose worker keeps dying (``KilledWorker``) is resubmitted
alone once, then recorded as failed. Outcomes go to the batch's tracker
(:class:`pipeline.batch.summary._Tracker`). Standard library only at import time.
"""

from __future__ import annotations

import logging
import os
import secrets
import signal
import sys
import time
from collections import deque

from ..segment_job import _one_line
from .task import THREAD_VARIABLES, ItemTask, _failed, run_item

log = logging.getLogger(__name__)


# ============================================================================== local pool


def _cpus() -> int:
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def worker_threads(jobs: int) -> int:
    """BLAS / OpenMP threads per local worker: the usable CPUs shared among ``jobs`` workers."""
    return max(1, _cpus() // max(1, jobs))


class _WorkerEnvironment:
    """Set the thread variables for spawned workers (absent ones only), restore them afterwards."""

    def __init__(self, threads: int):
        self.values = {v: str(threads) for v in THREAD_VARIABLES if v not in os.environ}

    def __enter__(self):
        os.environ.update(self.values)
        return self

    def __exit__(self, *exc):
        for v in self.values:
            os.environ.pop(v, None)


def _sigterm_exit(signum, frame):
    raise SystemExit(128 + signum)


def _init_worker(parent: int) -> None:
    """Pool initializer: the parent handles Ctrl-C; SIGTERM exits cleanly; die with the parent."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _sigterm_exit)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
        except Exception:  # no prctl: an orphan finishes its item (atomically) and exits
            pass
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)
    from ..allocator import tune_allocator

    tune_allocator()  # the worker process is ours, as the command line's is
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("nearrigid: %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    root.setLevel(logging.WARNING)


def _died_message(procs) -> str:
    codes = [p.exitcode for p in procs if p.exitcode not in (None, 0)]
    if codes and codes[0] < 0:
        try:
            how = f"killed by {signal.Signals(-codes[0]).name}"
        except ValueError:
            how = f"killed by signal {-codes[0]}"
    elif codes:
        how = f"exit code {codes[0]}"
    else:
        how = "terminated abruptly"
    return (f"the worker process died while computing this item ({how}: out of memory, or a crash in native "
            f"code)")


def _pool(jobs, ctx):
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_init_worker, initargs=(os.getpid(),))


def _processes(pool) -> list:
    # ProcessPoolExecutor keeps its worker processes in a private dict (stable since 3.3); needed
    # to stop them on Ctrl-C and to tell how a dead one ended.
    return list((getattr(pool, "_processes", None) or {}).values())


def _stop_pool(pool, grace: float = 10.0) -> None:
    """Cancel what has not started and end the workers: SIGTERM (clean exit), then SIGKILL."""
    procs = _processes(pool)
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + grace
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join(1.0)


def _run_isolated(task: ItemTask, ctx, fn, tracker) -> dict:
    """Run one item alone in a fresh one-worker pool; a dead worker is then this item's fault."""
    from concurrent.futures import FIRST_COMPLETED, wait
    from concurrent.futures.process import BrokenProcessPool

    pool = _pool(1, ctx)
    try:
        fut = pool.submit(fn, task)
        procs = _processes(pool)
        tracker.running.add(task.name)
        while not wait([fut], timeout=1.0, return_when=FIRST_COMPLETED)[0]:
            tracker.tick()
        try:
            return fut.result()
        except BrokenProcessPool:
            for p in procs:
                p.join(5.0)
            return _failed(task.name, "internal", _died_message(procs))
        except Exception as exc:
            return _failed(task.name, "internal", _one_line(f"{type(exc).__name__}: {exc}"))
    except BaseException:
        _stop_pool(pool)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _run_local(tasks: list, jobs: int, tracker, fn=None) -> None:
    """Run ``tasks`` on a spawn process pool of ``jobs`` workers, reporting to ``tracker``."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, wait
    from concurrent.futures.process import BrokenProcessPool

    fn = fn or run_item
    ctx = multiprocessing.get_context("spawn")
    queue = deque(tasks)
    with _WorkerEnvironment(worker_threads(jobs)):
        while queue:
            pool = _pool(min(jobs, len(queue)), ctx)
            inflight: dict = {}
            suspects: list = []
            broken = False
            try:
                while (queue or inflight) and not broken:
                    while queue and len(inflight) < jobs:
                        try:
                            fut = pool.submit(fn, queue[0])
                        except BrokenProcessPool:
                            broken = True
                            break
                        task = queue.popleft()
                        inflight[fut] = task
                        tracker.running.add(task.name)
                    if broken:
                        break
                    done, _ = wait(inflight, timeout=1.0, return_when=FIRST_COMPLETED)
                    tracker.tick()
                    for fut in done:
                        task = inflight.pop(fut)
                        try:
                            tracker.finished(fut.result())
                        except BrokenProcessPool:
                            suspects.append(task)
                            broken = True
                        except Exception as exc:  # e.g. an outcome that could not be pickled
                            tracker.finished(_failed(task.name, "internal", _one_line(f"{type(exc).__name__}: {exc}")))
                # Every future of a broken pool fails; the culprit is among those that were running.
                suspects += list(inflight.values())
                inflight.clear()
            except BaseException:
                _stop_pool(pool)
                raise
            pool.shutdown(wait=True, cancel_futures=True)
            if suspects:
                log.warning("a worker process died; rerunning %s one at a time", ", ".join(t.name for t in suspects))
                for task in suspects:
                    tracker.finished(_run_isolated(task, ctx, fn, tracker))


def _run_here(tasks: list, tracker, fn=None) -> None:
    """Run ``tasks`` one after another in this process (``--jobs 0``: debugging, no isolation)."""
    fn = fn or run_item
    for task in tasks:
        tracker.running.add(task.name)
        tracker.finished(fn(task))


# ============================================================================== Dask


def _dask_wait(client_wait, futures: dict, tracker, on_killed) -> None:
    """Report every future of ``futures`` (future -> task) as it completes; ``on_killed(task, exc)``
    for a task whose workers died (``KilledWorker``)."""
    pending = set(futures)
    while pending:
        try:
            res = client_wait(list(pending), timeout=1.0, return_when="FIRST_COMPLETED")
        except TimeoutError:
            tracker.tick()
            continue
        tracker.tick()
        for fut in res.done:
            task = futures[fut]
            if fut.status == "finished":
                tracker.finished(fut.result())
                continue
            exc = fut.exception() if fut.status == "error" else None
            if type(exc).__name__ == "KilledWorker":
                on_killed(task, exc)
            else:
                what = _one_line(f"{type(exc).__name__}: {exc}") if exc is not None else f"task {fut.status}"
                tracker.finished(_failed(task.name, "internal", what))
        pending = set(res.not_done)


def _run_dask(tasks: list, scheduler: str, tracker, fn=None) -> dict:
    """Submit ``tasks`` to the Dask scheduler at ``scheduler``; returns the backend description.

    A worker's death fails every task it held once Dask's retries
    (``distributed.scheduler.allowed-failures``) are used up, innocent queued ones included, so
    such tasks are submitted again one at a time, as the local pool does: only a task that kills
    a worker while alone on the cluster is recorded as failed.
    """
    from ..errors import InputError

    fn = fn or run_item
    try:
        from distributed import Client, wait
    except ImportError:
        raise InputError(scheduler, "--scheduler needs dask.distributed: pip install 'nearrigid[cluster]'") from None
    try:
        # Connect timeout: dask's distributed.comm.timeouts.connect (30 s unless configured).
        client = Client(scheduler)
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError(scheduler, f"cannot connect to the Dask scheduler ({_one_line(exc) or type(exc).__name__})") from None
    workers = len(client.scheduler_info().get("workers", {}))
    run_id = secrets.token_hex(4)
    futures: dict = {}
    killed: list = []

    def submit(task, attempt):
        fut = client.submit(fn, task, key=f"nearrigid-batch-{task.name}-{run_id}-{attempt}", pure=False)
        futures[fut] = task
        tracker.running.add(task.name)
        return {fut: task}

    def last_death(task, exc):
        first = _one_line(exc).split(". ")[0]
        tracker.finished(_failed(task.name, "internal", f"the Dask worker computing this item died, also with the "
                                                        f"item alone on the cluster ({type(exc).__name__}: {first})"))

    try:
        batch_futures = {}
        for task in tasks:
            batch_futures.update(submit(task, 0))
        _dask_wait(wait, batch_futures, tracker, lambda task, exc: killed.append(task))
        if killed:
            log.warning("a Dask worker died; resubmitting %s one at a time", ", ".join(t.name for t in killed))
        for task in killed:
            _dask_wait(wait, submit(task, 1), tracker, last_death)
    except BaseException:
        if futures:
            client.cancel(list(futures))
        raise
    finally:
        client.close()
    return {"kind": "dask", "scheduler": scheduler, "workers": workers}
