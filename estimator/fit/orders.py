"""Model orders by BIC: :func:`select_order` fits each candidate order (M, N, N_TP, N_TR, N_TE and
the excitation shapes, :func:`default_orders`) by maximum likelihood on the training span
(:func:`estimator.fit.identify.fit`) and chooses the lowest BIC, with the log-likelihood of the
frames after the span as a check."""

from __future__ import annotations

import contextlib
import math
import multiprocessing
import os
import signal
from concurrent.futures import CancelledError, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Callable

import numpy as np

from estimator.fit.identify import FitResult, finite_or_none, fit
from estimator.model.config import MembraneConfig, ModelParams

__all__ = ["OrderCandidate", "OrderSelection", "default_orders", "select_order"]


@dataclass(frozen=True)
class OrderCandidate:
    """One model order of :func:`select_order` and its fit."""

    changes: dict
    n_states: int
    fit: FitResult | None
    error: str | None = None

    @property
    def bic(self) -> float:
        return self.fit.bic if self.fit is not None else math.inf


@dataclass(frozen=True)
class OrderSelection:
    """The candidates of :func:`select_order`, best (lowest BIC) first, and the chosen one."""

    candidates: list[OrderCandidate]
    chosen: OrderCandidate
    interrupted: bool = False

    def to_json(self) -> dict:
        return {"chosen": self.chosen.changes, "interrupted": self.interrupted, "candidates": [
            {"order": c.changes, "n_states": c.n_states, "bic": finite_or_none(c.bic),
             "aic": None if c.fit is None else c.fit.aic,
             "log_likelihood": None if c.fit is None else c.fit.log_likelihood,
             "held_out_log_likelihood_per_measurement": None if c.fit is None else c.fit.held_out_log_likelihood,
             "error": c.error} for c in self.candidates]}


def default_orders(base: ModelParams) -> list[dict]:
    """The candidate orders: the modes (M, N), the harmonics (N_TP, N_TR when breathing) and the
    excitation shapes (N_TE, uniform or modes)."""
    cands = []
    for M, N in ((1, 0), (1, 1), (2, 1), (2, 2), (3, 3)):
        cands.append(dict(M=M, N=N))
    for n_tp in (3, 5, 8):
        cands.append(dict(n_tp=n_tp))
    for n_te, exc in ((1, "uniform"), (2, "uniform"), (1, "modes"), (3, "modes")):
        cands.append(dict(n_te=n_te, excitation=exc))
    if base.respiratory:
        for n_tr in (1, 2, 3):
            cands.append(dict(n_tr=n_tr))
    return cands


#: What :func:`_fit_candidate` fits: set by :func:`select_order` before its worker processes are
#: forked (they inherit it: the ``build`` closure need not be pickled).
_JOB: tuple | None = None


def _quiet_worker() -> None:
    """A worker process ignores Ctrl-C while it waits for a candidate (no traceback from an idle
    worker); :func:`_fit_candidate` hears it while it fits."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _fit_candidate(i: int) -> OrderCandidate:
    in_worker = multiprocessing.parent_process() is not None
    if in_worker:
        signal.signal(signal.SIGINT, signal.default_int_handler)      # a fit stops with its best so far
    try:
        return _fit_one(i)
    finally:
        if in_worker:
            signal.signal(signal.SIGINT, signal.SIG_IGN)


def _fit_one(i: int) -> OrderCandidate:
    base, build, t, measured, train_until, fit_options, candidates = _JOB
    changes = candidates[i]
    try:
        model = base.replace(**changes)
        build(model)                                  # a candidate that cannot be built fails here
        n_states = 2 * model.n_ef + model.n_z + model.n_freq_states
        res = fit(model, build, t, measured, train_until=train_until, **fit_options)
        return OrderCandidate(dict(changes), n_states, res)
    except ValueError as e:
        return OrderCandidate(dict(changes), 0, None, str(e))


def select_order(base: ModelParams, build: Callable[[ModelParams], MembraneConfig], t: np.ndarray,
                 measured: np.ndarray, *, candidates=None, train_until: float | None = None,
                 progress: Callable[[int, int], None] | None = None, workers: int = 1,
                 **fit_options) -> OrderSelection:
    """Fit each candidate order (changes of ``base``) and choose the lowest BIC on the
    training span; candidates that cannot be built (too few collocation points) are listed
    with their error. ``fit_options`` go to :func:`fit` (fewer design points by default).

    ``workers`` > 1 fits the candidates in that many forked processes (each fit is the same
    computation as in one process: the same design, the same start, BLAS on one thread)."""
    global _JOB
    candidates = default_orders(base) if candidates is None else list(candidates)
    fit_options = {"n_design": 8, "n_local": 1, "max_evaluations": 200, **fit_options}
    workers = max(1, min(int(workers), len(candidates)))
    if workers > 1 and "fork" not in multiprocessing.get_all_start_methods():
        workers = 1                                   # the job is inherited, not pickled: fork only
    _JOB = (base, build, t, measured, train_until, fit_options, candidates)
    out: list[OrderCandidate] = []
    interrupted = False
    try:
        if progress is not None:
            progress(0, len(candidates))
        if workers == 1:
            try:
                for i in range(len(candidates)):
                    out.append(_fit_candidate(i))
                    if progress is not None:
                        progress(len(out), len(candidates))
            except KeyboardInterrupt:
                interrupted = True                    # the candidates fitted so far (a fit stops with its best)
        else:
            out, interrupted = _fit_in_processes(len(candidates), workers, progress)
    finally:
        _JOB = None
    if interrupted and not out:
        raise KeyboardInterrupt
    out.sort(key=lambda c: c.bic)
    if not math.isfinite(out[0].bic):
        if interrupted:
            raise KeyboardInterrupt
        raise ValueError("no candidate order could be fitted: " + "; ".join(f"{c.changes}: {c.error}" for c in out))
    return OrderSelection(out, out[0], interrupted)


def _fit_in_processes(n: int, workers: int, progress) -> tuple[list[OrderCandidate], bool]:
    """The candidates fitted in ``workers`` forked processes. Ctrl-C (SIGINT to the process group:
    each worker's fit stops with its best so far and returns it) or SIGTERM to this process (the
    workers are sent SIGINT) stops the selection: the candidates not started are cancelled, those
    running return their best so far, and ``(fitted, True)`` is returned."""
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork"), initializer=_quiet_worker)
    futures = [pool.submit(_fit_candidate, i) for i in range(n)]
    done: list[OrderCandidate] = []
    interrupted = False
    try:
        for f in futures:
            while True:
                try:
                    c = f.result()
                    break
                except KeyboardInterrupt:
                    if not interrupted:
                        interrupted = True
                        for g in futures:
                            g.cancel()
                        for p in multiprocessing.active_children():      # a SIGTERM reached this process only
                            with contextlib.suppress(ProcessLookupError):
                                os.kill(p.pid, signal.SIGINT)
                except (CancelledError, BrokenProcessPool):
                    c = None
                    break
            if c is not None:
                done.append(c)
                if progress is not None:
                    progress(len(done), n)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return done, interrupted
