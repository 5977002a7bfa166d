"""Small meshes are segmented with one BLAS thread; large ones keep the caller's threads."""

from __future__ import annotations

from threadpoolctl import threadpool_info, threadpool_limits

from pipeline import run


def _blas_threads() -> list:
    return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]


def test_one_blas_thread_up_to_the_limit_and_the_callers_count_after():
    with threadpool_limits(limits=2, user_api="blas"):
        outside = _blas_threads()
        assert outside and all(n == 2 for n in outside)
        with run._blas_threads(run.ONE_BLAS_THREAD_FACES):
            assert all(n == 1 for n in _blas_threads())
        assert _blas_threads() == outside
        with run._blas_threads(run.ONE_BLAS_THREAD_FACES + 1):
            assert _blas_threads() == outside
