"""BLAS threads: the filter's small matrix products run several times slower with BLAS's threads
on these 2-core machines, so its hot loops pin BLAS to one (threadpoolctl).

    with one_blas_thread():
        run = run_filter(config, t, measured, horizons_s=(0.1,))
"""

from __future__ import annotations

from threadpoolctl import ThreadpoolController

__all__ = ["one_blas_thread"]

_THREADPOOLS = ThreadpoolController()


def one_blas_thread():
    """A context in which BLAS uses one thread; the controller is made once, not per run."""
    return _THREADPOOLS.limit(limits=1, user_api="blas")
