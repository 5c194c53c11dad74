"""one_blas_thread pins BLAS to one thread inside the context and restores it after (threadpoolctl's
own report is the reference)."""

from threadpoolctl import threadpool_info

from common.threads import one_blas_thread


def _blas_threads():
    return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]


def test_one_blas_thread_inside_and_restored_after():
    import numpy as np

    np.dot(np.ones((4, 4)), np.ones((4, 4)))          # BLAS loaded
    before = _blas_threads()
    with one_blas_thread():
        assert all(n == 1 for n in _blas_threads())
    assert _blas_threads() == before
