"""Predictions ahead of a finished run (estimator/run/ahead.py) against scipy's expm of the model's
generator, at the fundamentals of each source frame."""

import numpy as np
import pytest
from scipy.linalg import expm

from estimator import (
    MembraneDynamics,
    MembraneEstimator,
    ModalBasis,
    ahead_predictions,
    deflection_series,
    lead_source_frames,
    run_filter,
)
from estimator.run.horizon import safe_ahead

from .test_filter_run import _single_mode_config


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
