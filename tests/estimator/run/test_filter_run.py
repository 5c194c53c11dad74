"""A whole run: the horizon rule by brute force, predictions ahead against scipy's expm."""

import numpy as np
import pytest
from scipy.linalg import expm

from estimator import (
    MembraneConfig,
    MembraneDynamics,
    MembraneEstimator,
    ModalBasis,
    ahead_predictions,
    deflection_series,
    lead_source_frames,
    run_filter,
)
from estimator.run.horizon import safe_ahead


def test_lead_source_frames_by_brute_force():
    t = np.cumsum(np.random.default_rng(0).choice([1 / 72, 2 / 72, 0.05], 200))
    for h in (0.0, 1 / 72, 0.1, 0.37):
        j = lead_source_frames(t, h)
        for k in range(t.size):
            earlier = [i for i in range(t.size) if t[i] <= t[k] - h + 1e-9]
            assert j[k] == (earlier[-1] if earlier else -1)


def _single_mode_config(**kw):
    rng = np.random.default_rng(2)
    n = 8
    return MembraneConfig(marker_r_mm=60 * np.sqrt(rng.uniform(0.02, 0.8, n)), marker_phi=rng.uniform(-3, 3, n),
                          measurement=tuple(range(6)), M=1, N=0, n_tp=2, excitation="modes", **kw)


def test_predictions_ahead_against_expm_of_the_generator():
    cfg = _single_mode_config()
    t = np.arange(0, 4, 1 / 72)
    shape = ModalBasis(1, 0, 60.0).values(cfg.marker_r_mm, cfg.marker_phi)[:, 0]
    u = 4 * np.sin(2 * np.pi * 0.653 * t)[:, None] * shape[None, :]
    u[::3, 2] = np.nan
    run = run_filter(cfg, t, u, horizons_s=(0.0, 0.1), keep_covariance=True)
    np.testing.assert_allclose(run.ahead_mm[0], run.posterior_mm, atol=1e-12)   # zero lead: the posterior
    A_c = MembraneDynamics(cfg).A_c
    k = 250                                   # made from a locked frame (2 periods after the start)
    j = lead_source_frames(t, 0.1)[k]
    assert run.locked[j] and not run.locked[0]
    # the model's own prediction is expm of the generator applied to frame j's posterior state
    model = ahead_predictions(MembraneEstimator(cfg), t, run.states, (0.0, 0.1))
    alpha = (expm(A_c * (t[k] - t[j])) @ run.states[j])[:1]
    np.testing.assert_allclose(model[1, k], shape * alpha[0], rtol=1e-9)
    # what the run reports is that prediction combined with the motion a period before at every frame
    # (estimator.run.horizon.safe_ahead, tested on its own in test_horizon.py)
    combined = safe_ahead(t, model, run.posterior_mm, None, run.omega_hz, (0.0, 0.1),
                          guess_period=1 / 0.653)
    np.testing.assert_allclose(run.ahead_mm, combined, rtol=0, atol=1e-12, equal_nan=True)
    assert np.all(np.isnan(run.ahead_mm[1, :7]))                                # nothing 0.1 s before the start
    # the posterior at the markers from the states, and its std from the kept covariance
    mean, std = deflection_series(run, ModalBasis(1, 0, 60.0).values([cfg.marker_r_mm[7]], [cfg.marker_phi[7]]))
    np.testing.assert_allclose(mean[:, 0], run.posterior_mm[:, 7], rtol=1e-12)
    np.testing.assert_allclose(std[:, 0], run.posterior_std_mm[:, 7], rtol=1e-9)
    assert run.total_log_likelihood == pytest.approx(run.log_likelihood.sum())


def test_predictions_ahead_at_moved_fundamentals_against_expm():
    """Where the reference fundamentals moved during the run (a tracked frequency's rebins), each
    prediction ahead is expm of the generator at the fundamentals of the frame it was made from."""
    cfg = _single_mode_config()
    t = np.arange(0, 3, 1 / 72)
    states = np.random.default_rng(4).normal(size=(t.size, MembraneEstimator(cfg).n_state))
    omegas = [cfg.omega, 1.07 * cfg.omega, 0.96 * cfg.omega]
    which = np.minimum(np.arange(t.size) * 3 // t.size, 2)            # three spans of fundamentals
    omega_ref = np.column_stack([np.take(omegas, which), np.zeros(t.size)])
    model = ahead_predictions(MembraneEstimator(cfg), t, states, (1 / 72, 0.1, 0.25), omega_ref=omega_ref)
    shape = ModalBasis(1, 0, 60.0).values(cfg.marker_r_mm, cfg.marker_phi)[:, 0]
    generators = [MembraneDynamics(cfg.replace(omega=om)).A_c for om in omegas]
    for h, lead in enumerate((1 / 72, 0.1, 0.25)):
        j = lead_source_frames(t, lead)
        for k in (30, 71, 72, 150, 160, 200):                        # within and across the spans
            if j[k] < 0:
                continue
            alpha = expm(generators[which[j[k]]] * (t[k] - t[j[k]])) @ states[j[k]]
            np.testing.assert_allclose(model[h, k], shape * alpha[0], rtol=1e-9, atol=1e-12)


def test_run_needs_one_source_of_measurements():
    cfg = _single_mode_config()
    with pytest.raises(ValueError, match="either"):
        run_filter(cfg, np.arange(3.0))
    with pytest.raises(ValueError, match=r"expected \(F=3, n_markers=8\)"):
        run_filter(cfg, np.arange(3.0), np.zeros((3, 7)))


def test_measure_callback_sees_the_prior():
    cfg = _single_mode_config()
    seen = []

    def measure(k, prior, std):
        seen.append((prior.copy(), std.copy()))
        return np.zeros(cfg.n_markers)

    run = run_filter(cfg, np.arange(5) / 72, measure=measure)
    assert len(seen) == 5
    for k, (prior, std) in enumerate(seen):
        np.testing.assert_array_equal(prior, run.prior_mm[k])
        np.testing.assert_array_equal(std, run.prior_std_mm[k])


@pytest.mark.parametrize("pause_s", [30.0, 3600.0])
def test_a_long_pause_starts_the_filter_afresh(pause_s):
    """A closed-form single-mode motion with a pause in the timestamps: the filter re-initialises
    (wide prior, no prediction across the pause), recovers the motion after it, and the compiled
    and numpy paths agree."""
    cfg = _single_mode_config(omega=2 * np.pi * 0.653, sigma_v_mm=0.05)
    t = np.arange(0, 8, 1 / 72)
    t[t >= 4] += pause_s
    shape = ModalBasis(1, 0, 60.0).values(cfg.marker_r_mm, cfg.marker_phi)[:, 0]
    u = 4 * np.sin(2 * np.pi * 0.653 * t)[:, None] * shape[None, :]
    runs = [run_filter(cfg, t, u, horizons_s=(0.1,), backend=b) for b in ("numba", "numpy")]
    k = int(np.searchsorted(t, 4.0 + pause_s))
    for r in runs:
        assert r.gaps == (pytest.approx(t[k - 1]),)
        assert np.all(np.isfinite(r.posterior_mm)) and np.all(np.isfinite(r.prior_std_mm))
        # the prior of the first frame after the pause is the wide one, not a prediction across it
        assert r.prior_std_mm[k].min() > 5 * r.prior_std_mm[k - 1].max()
        # nothing is predicted across the pause; after it the motion is recovered
        assert np.all(np.isnan(r.ahead_mm[0, k:k + 7])) and np.all(np.isfinite(r.ahead_mm[0, k + 8:]))
        late = slice(k + 72, None)
        held = [6, 7]
        assert np.abs(r.posterior_mm[late][:, held] - u[late][:, held]).mean() < 0.1
    np.testing.assert_allclose(runs[0].posterior_mm, runs[1].posterior_mm, atol=1e-8)


def test_max_gap_must_be_positive():
    with pytest.raises(ValueError, match="max_gap_s"):
        _single_mode_config(max_gap_s=0.0)


def _burst_run(action, backend):
    cfg = _single_mode_config(omega=2 * np.pi * 0.653, sigma_v_mm=0.05, on_divergence=action)
    t = np.arange(0, 10, 1 / 72)
    shape = ModalBasis(1, 0, 60.0).values(cfg.marker_r_mm, cfg.marker_phi)[:, 0]
    u = 4 * np.sin(2 * np.pi * 0.653 * t)[:, None] * shape[None, :]
    burst = (t >= 4) & (t < 5.5)
    u[burst] += np.random.default_rng(0).normal(0, 30.0, u[burst].shape)     # 1.5 s of wild measurements
    return run_filter(cfg, t, u, horizons_s=(0.1,), backend=backend), t, u
