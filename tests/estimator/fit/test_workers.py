"""The fit on several cores (estimator/fit_workers.py): the parameters it was drawn with are
recovered, with the one process's values; the Hessian against a closed form; Ctrl-C and a
stop request keep the best so far and leave no worker behind."""

import multiprocessing
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from estimator.fit.identify import fit
from estimator.fit.workers import FitWorkers, can_fork, hessian
from tests.estimator.fit.test_identify import FREE, _problem

needs_fork = pytest.mark.skipif(not can_fork(), reason="the fit's workers are forked")


def test_hessian_of_a_quadratic_is_its_matrix():
    """Central differences are exact on a quadratic (to rounding): f = x^T A x / 2 + b^T x."""
    rng = np.random.default_rng(0)
    B = rng.normal(size=(4, 4))
    A, b = B @ B.T + np.eye(4), rng.normal(size=4)
    x = rng.normal(size=4)
    H = hessian(lambda pts: [0.5 * p @ A @ p + b @ p for p in pts], x, h=1e-2)
    np.testing.assert_allclose(H, A, rtol=1e-6, atol=1e-6)


def test_hessian_of_a_smooth_function_is_its_closed_form_to_second_order():
    """f = exp(a.x) + sin(x_0 x_1) + x_2^2 x_3: the Hessian in closed form; the stencil's error
    is O(h^2) (a tenth of h^2 relative here), and it takes k^2 + k + 1 evaluations."""
    a = np.array([0.3, -0.2, 0.5, 0.1])

    def f(p):
        return np.exp(a @ p) + np.sin(p[0] * p[1]) + p[2] ** 2 * p[3]

    x = np.array([0.4, -0.7, 1.1, 0.6])
    want = np.exp(a @ x) * np.outer(a, a)
    c, s = np.cos(x[0] * x[1]), np.sin(x[0] * x[1])
    want[0, 0] += -s * x[1] ** 2
    want[1, 1] += -s * x[0] ** 2
    want[0, 1] += c - s * x[0] * x[1]
    want[1, 0] = want[0, 1]
    want[2, 2] += 2 * x[3]
    want[2, 3] += 2 * x[2]
    want[3, 2] = want[2, 3]
    calls = []
    H = hessian(lambda pts: calls.append(len(pts)) or [f(p) for p in pts], x, h=1e-3)
    assert calls == [4 * 4 + 4 + 1]
    np.testing.assert_allclose(H, want, rtol=0, atol=1e-5)


@needs_fork
def test_two_workers_recover_the_drawn_parameters_with_the_one_process_values():
    truth, start, build, t, measured, _ = _problem(5)
    one = fit(start, build, t, measured, free=FREE, n_design=4, n_local=2)
    two = fit(start, build, t, measured, free=FREE, n_design=4, n_local=2, workers=2)
    assert not two.interrupted
    for k in FREE:                                   # the truth within 3 standard errors
        assert abs(two.values[k] - getattr(truth, k)) <= 3 * two.std_errors[k], (k, two.values[k], getattr(truth, k))
    assert two.values == one.values and two.std_errors == one.std_errors
    assert two.n_evaluations == one.n_evaluations and two.log_likelihood == one.log_likelihood
    assert not multiprocessing.active_children()


@needs_fork
def test_a_stop_request_keeps_the_best_so_far_and_ends_the_workers():
    _, start, build, t, measured, _ = _problem(1)
    t0 = time.perf_counter()
    seen = []
    res = fit(start, build, t, measured, free=FREE, n_design=4, n_local=2, max_evaluations=100000, workers=2,
              progress=lambda n, best: seen.append(n), should_stop=lambda: time.perf_counter() - t0 > 3.0)
    assert res.interrupted and res.n_evaluations > 0 and np.isfinite(res.log_likelihood)
    assert seen and seen[-1] == res.n_evaluations
    assert all(v > 0 for v in res.values.values())
    assert not multiprocessing.active_children()


@needs_fork
def test_ctrl_c_to_the_process_group_stops_a_parallel_fit_with_the_best_so_far():
    script = textwrap.dedent("""
        import multiprocessing, sys
        from estimator.fit.identify import fit
        from tests.estimator.fit.test_identify import FREE, _problem
        _, start, build, t, measured, _ = _problem(1)
        def progress(n, best):
            if n >= 5:
                print("running", flush=True)
        res = fit(start, build, t, measured, free=FREE, n_design=4, n_local=2, max_evaluations=100000,
                  workers=2, progress=progress)
        print("interrupted", res.interrupted, res.n_evaluations, len(multiprocessing.active_children()), flush=True)
    """)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        for line in proc.stdout:
            if line.startswith("running"):
                break
        time.sleep(1.0)
        os.killpg(proc.pid, signal.SIGINT)             # what Ctrl-C in a terminal sends
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    last = out.strip().splitlines()[-1].split()
    assert proc.returncode == 0, err
    assert last[:2] == ["interrupted", "True"] and int(last[2]) > 5 and last[3] == "0", out
    assert "Traceback" not in err, err


class _SignalProbe:
    """An objective for the workers to evaluate: 1 where the worker ignores SIGINT and takes
    SIGTERM's default action, 0 otherwise."""

    free = ("a",)

    def __init__(self):
        self.n, self.best, self.progress, self.should_stop = 0, (np.inf, None), None, None

    def __call__(self, theta):
        ok = signal.getsignal(signal.SIGTERM) == signal.SIG_DFL and signal.getsignal(signal.SIGINT) == signal.SIG_IGN
        return 1.0 if ok else 0.0


@needs_fork
def test_the_workers_take_sigterms_default_action_whatever_the_parent_handles():
    """The command installs a SIGTERM handler that raises in the main thread, and forked workers
    inherit it; SIGTERM is how the parent stops them. With that handler a worker ends with a
    traceback of the command's exception, or, when the signal lands on one of its BLAS threads
    while its main thread waits for work in a semaphore, not at all (a test run hung so, the
    parent waiting on it). The workers take SIGTERM's default action and ignore Ctrl-C."""
    from app.cli import _on_sigterm

    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        with FitWorkers(_SignalProbe(), 2) as workers:
            assert workers.map([np.zeros(1)] * 6) == [1.0] * 6
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert not multiprocessing.active_children()
