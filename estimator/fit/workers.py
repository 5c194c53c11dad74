"""A fit's objective evaluated on several cores: forked worker processes for the parts of
:func:`estimator.fit.identify.fit` that are independent evaluations (the global design, the
local searches from different starts, the points of the Hessian).

Each evaluation is the same computation as in one process (the same objective, BLAS on one
thread), and the results come back in order, so a fit on several cores returns the values a
fit in one process returns. The workers share two things with the parent: a count of the
evaluations and the best value with its parameters, which the parent reads while it waits
(the progress it reports, and the best so far when it is stopped).

Ctrl-C is the parent's: the workers ignore it, and the parent stops them (SIGTERM, with its
default action in the workers) and keeps the best so far, as the one-process fit does. ``should_stop`` is checked by the parent while it waits.
Fork only (the objective holds closures that are inherited, not pickled).
"""

from __future__ import annotations

import math
import multiprocessing
import signal
from collections.abc import Callable

import numpy as np
from scipy import optimize

__all__ = ["FitWorkers", "can_fork", "hessian"]

#: What the workers evaluate: ``(objective, evaluation count, best value, best parameters)``,
#: set before they are forked (they inherit it).
_STATE: tuple | None = None


def can_fork() -> bool:
    return "fork" in multiprocessing.get_all_start_methods()


def _init_worker() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)        # Ctrl-C is the parent's to handle
    # the parent's stop is SIGTERM (Pool.terminate): its default action, whatever handler the
    # parent had (the command's raises in the main thread, which a worker waiting for work in a
    # semaphore never sees when BLAS's threads take the signal: the parent then waits forever)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    obj = _STATE[0]
    obj.progress, obj.should_stop = _report, None


def _report(n: int, best: float) -> None:
    """The objective's progress callback in a worker: count the evaluation, share a new best."""
    obj, count, best_value, best_x = _STATE
    with count.get_lock():
        count.value += 1
    value, x = obj.best
    if value < best_value.value:
        with best_value.get_lock():
            if value < best_value.value:
                best_value.value = value
                best_x[:] = x


def _evaluate(theta):
    return _STATE[0](theta)


def _search(start, bounds, options) -> None:
    optimize.minimize(_STATE[0], start, method="Powell", bounds=bounds, options=options)


class FitWorkers:
    """``workers`` forked processes evaluating ``obj`` (an :class:`estimator.fit.identify._Objective`).

    ``map(points)`` evaluates points (in order); ``searches(starts, bounds, options)`` runs
    Powell's method from each start. Both raise KeyboardInterrupt when Ctrl-C or
    ``should_stop`` stops them; the objective's ``n`` and ``best`` then hold what the workers
    reached. Use as a context manager: the workers end with it.
    """

    def __init__(self, obj, workers: int, should_stop=None):
        global _STATE
        ctx = multiprocessing.get_context("fork")
        self.obj, self.should_stop = obj, should_stop
        self._n0 = obj.n
        self._count = ctx.Value("q", 0)
        self._best_value = ctx.Value("d", obj.best[0] if math.isfinite(obj.best[0]) else math.inf)
        self._best_x = ctx.Array("d", len(obj.free))
        if obj.best[1] is not None:
            self._best_x[:] = obj.best[1]
        # held while the pool lives: a worker that dies is forked again from here
        _STATE = (obj, self._count, self._best_value, self._best_x)
        self._pool = ctx.Pool(workers, initializer=_init_worker)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        global _STATE
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.terminate()                            # also stops work still running
            pool.join()
            _STATE = None

    def _sync(self) -> None:
        obj = self.obj
        obj.n = self._n0 + self._count.value
        if self._best_value.value < obj.best[0]:
            obj.best = (self._best_value.value, np.array(self._best_x[:]))
        if obj.progress is not None:
            obj.progress(obj.n, -obj.best[0])

    def _run(self, tasks):
        try:
            for task in tasks:
                while not task.ready():
                    if self.should_stop is not None and self.should_stop():
                        raise KeyboardInterrupt
                    task.wait(0.25)
                    self._sync()
            self._sync()
            return [task.get() for task in tasks]
        except KeyboardInterrupt:
            self.close()
            self._sync()
            raise

    def map(self, points) -> list[float]:
        return self._run([self._pool.apply_async(_evaluate, (np.asarray(p, float),)) for p in points])

    def searches(self, starts, bounds, options) -> None:
        self._run([self._pool.apply_async(_search, (np.asarray(s, float), bounds, options)) for s in starts])


def hessian(evaluate: Callable, x: np.ndarray, h: float = 1e-3) -> np.ndarray:
    """Central-difference Hessian at ``x`` (``k^2 + k + 1`` evaluations), with ``evaluate(points)``
    the objective's values at a list of points.

    The diagonal from ``f(x +- h e_i)``; each off-diagonal from the two diagonal steps
    ``f(x + h e_i + h e_j)`` and ``f(x - h e_i - h e_j)`` with the axis steps already taken:
    ``(f(x+h(ei+ej)) + f(x-h(ei+ej)) - f(x+h ei) - f(x-h ei) - f(x+h ej) - f(x-h ej) + 2 f(x)) / (2 h^2)``,
    second-order accurate as the four-point stencil is (Abramowitz and Stegun 25.3.27), with two
    evaluations a pair instead of four (57 instead of 99 for the default fit's 7 parameters).
    """
    k = x.size
    e = np.eye(k) * h
    points = [x]
    for i in range(k):
        points += [x + e[i], x - e[i]]
    for i in range(k):
        for j in range(i):
            points += [x + e[i] + e[j], x - e[i] - e[j]]
    f = np.asarray(evaluate(points), dtype=np.float64)
    f0, fp, fm = f[0], f[1:2 * k + 1:2], f[2:2 * k + 1:2]
    H = np.diag((fp - 2 * f0 + fm) / h**2)
    o = 2 * k + 1
    for i in range(k):
        for j in range(i):
            a, b = f[o], f[o + 1]
            o += 2
            H[i, j] = H[j, i] = (a + b - fp[i] - fm[i] - fp[j] - fm[j] + 2 * f0) / (2 * h * h)
    return H
