"""The frame loop (estimator/filter/loop.py): the measure callback sees the prior, the online object is
asked exactly where its rule says (both backends alike), a transition without the kernel's block
structure falls back to the frame-by-frame path from the start and gives its numbers, and a numpy
smoother store beyond its bound is refused before it is allocated."""

import numpy as np
import pytest

from common.threads import one_blas_thread
from estimator import MembraneEstimator, NotBlockStructured, run_filter, run_frames
from estimator.filter import kernel
from estimator.filter.frames import StoreTooLarge
from estimator.filter.loop import filter_span, step_frames
from estimator.filter.transition import TransitionTables

from .test_kernel import _scenario


def test_measure_callback_sees_the_prior():
    cfg, t, _ = _scenario(F=5)
    seen = []

    def measure(k, prior, std):
        seen.append((prior.copy(), std.copy()))
        return np.zeros(cfg.n_markers)

    run = run_filter(cfg, t, measure=measure, horizons_s=(0.05,))
    assert len(seen) == 5
    for k, (prior, std) in enumerate(seen):
        np.testing.assert_array_equal(prior, run.prior_mm[k])
        np.testing.assert_array_equal(std, run.prior_std_mm[k])


class _Recorder:
    """An online object that asks for a decision every second and restarts nothing."""

    def __init__(self, config):
        self.offers, self.decisions = [], []

    def next_due(self, est):
        return est.segment_start + 1.0 * (len(self.decisions) + 1)

    def offer(self, est, t, used, offered):
        self.offers.append(t)
        if t >= self.next_due(est):
            self.decisions.append(t)
        return False

    def decide(self, est, t, ts, used, offered):
        assert ts[-1] == t and used.shape == offered.shape == (ts.size, est.n_measurement)
        self.decisions.append(t)
        return False


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_a_decision_is_asked_for_at_the_first_frame_at_or_after_it_is_due(backend):
    if backend == "numba" and not kernel.HAVE_NUMBA:
        pytest.fail("numba is a dependency of the project (pyproject.toml)")
    cfg, t, u = _scenario(F=400)
    _, online, _ = run_frames(cfg, t, u, new_online=_Recorder, backend=backend)
    due = [t[int(np.searchsorted(t, t[0] + s, side="left"))] for s in range(1, 20) if t[0] + s <= t[-1]]
    assert online.decisions == due
    if backend == "numpy":
        assert online.offers == list(t)


def test_a_transition_without_the_block_structure_runs_frame_by_frame_from_the_start(monkeypatch):
    """The kernel's tables refused at the 30th call (as a transition whose modes couple is): the run
    starts again on the numpy path and gives exactly the numpy backend's numbers."""
    cfg, t, u = _scenario(F=300, frequency="track")
    reference = run_filter(cfg, t, u, horizons_s=(0.1,), backend="numpy")
    calls = [0]
    real = TransitionTables.blocks

    def refusing(self, dt, omega_ref):
        calls[0] += 1
        if calls[0] >= 30:
            raise NotBlockStructured("the transition is not block-structured (a test)")
        return real(self, dt, omega_ref)

    monkeypatch.setattr(TransitionTables, "blocks", refusing)
    est, _, record = run_frames(cfg, t, u)
    assert est.backend == "numpy" and calls[0] >= 30
    for name in ("prior_mm", "posterior_mm", "states", "omega_ref"):
        np.testing.assert_array_equal(getattr(record, name), getattr(reference, name), err_msg=name)


def test_filter_span_is_the_estimators_own_updates():
    cfg, t, u = _scenario(F=120)
    est, _ = filter_span(cfg, t, u, backend="numpy")
    ref = MembraneEstimator(cfg, backend="numpy")
    with one_blas_thread():                              # the loop's own BLAS (threads round otherwise)
        for k in range(t.size):
            ref.update(u[k, list(cfg.measurement)], None, t[k])
    np.testing.assert_array_equal(est.x, ref.x)
    np.testing.assert_array_equal(est.P, ref.P)


def test_a_numpy_smoother_store_beyond_its_bound_is_refused_before_allocation():
    cfg, t, u = _scenario(F=50)
    est = MembraneEstimator(cfg, backend="numpy")
    with pytest.raises(StoreTooLarge, match="needs .* GB"):
        step_frames(est, t, lambda k, p, s: u[k], store={"max_bytes": 1000})
    store = {"max_bytes": 1e12}
    step_frames(MembraneEstimator(cfg, backend="numpy"), t, lambda k, p, s: u[k], store=store)
    assert store["kind"] == "numpy" and store["P"].shape == (50, est.n_state, est.n_state) and store["starts"] == [0]
