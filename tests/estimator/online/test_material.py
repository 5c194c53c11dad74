"""The material identified at the acquisition (estimator/material.py) against data drawn from the
model with known parameters, and the restarts that re-filter the acquisition span."""

import numpy as np
import pytest
from scipy.linalg import expm

from estimator import MembraneConfig, choose_measurement_markers, run_filter
from estimator.model.dynamics import MembraneDynamics
from estimator.model.simulate import sample_model
from estimator.online.material import MU_EVIDENCE, identify_mu


def _sampled(mu, seconds=12.0, seed=1):
    """Deflections drawn from the model (estimator.model.simulate) of a membrane of ``mu`` driven at 1 Hz,
    30 of 40 markers measured, half of the values missing: (config, t, measured, truth)."""
    rng = np.random.default_rng(0)
    n = 40
    r, phi = 60 * np.sqrt(rng.uniform(0.01, 0.85, n)), rng.uniform(-np.pi, np.pi, n)
    cfg = MembraneConfig(marker_r_mm=r, marker_phi=phi, measurement=choose_measurement_markers(n, 30, 0), mu=mu,
                         omega=2 * np.pi * 1.0, sigma_v_mm=0.05)
    t = np.arange(0, seconds, 1 / 72)
    y, u = sample_model(cfg, t, rng=seed, missing=0.5)
    return cfg, t, y, u


@pytest.mark.parametrize("mu", [600.0, 950.0, 1500.0])
def test_identify_mu_recovers_the_material_the_data_were_drawn_with(mu):
    cfg, t, y, _ = _sampled(mu)
    first = t < 6.0
    found, gain, n_eval = identify_mu(cfg.replace(mu=950.0), t[first], y[first][:, list(cfg.measurement)])
    assert found == pytest.approx(mu, rel=0.01)
    assert n_eval <= 20
    if mu != 950.0:                         # far from the model's: overwhelming evidence
        assert gain > 100 * MU_EVIDENCE


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_a_run_switches_to_the_identified_mu_and_predicts_the_held_out_markers(backend):
    """A model of mu = 950 on a membrane of 1500, its fundamental acquired at 6 s: mu is identified
    there and the model switches; from a second later the held-out markers' one-frame-ahead error
    against the noise-free truth is a small fraction of the run's without identification."""
    truth, t, y, u = _sampled(1500.0)
    cfg = truth.replace(mu=950.0, frequency="track", acquire_s=6.0, omega=2 * np.pi * 0.95)
    on = run_filter(cfg, t, y, horizons_s=(), backend=backend)
    off = run_filter(cfg.replace(identify_mu=False), t, y, horizons_s=(), backend=backend)
    (t_id, mu0, mu, switched), = on.mu_identified
    assert switched and mu0 == 950.0 and 6.0 <= t_id < 6.0 + 2 / 72
    assert mu == pytest.approx(1500.0, rel=0.01) and off.mu_identified == ()
    assert on.config.mu == off.config.mu == 950.0       # the model the run started with: run again, the same run
    late, held = t >= 7.0, np.setdiff1d(np.arange(truth.n_markers), truth.measurement)
    err_on = np.abs(on.prior_mm[late][:, held] - u[late][:, held]).mean()
    err_off = np.abs(off.prior_mm[late][:, held] - u[late][:, held]).mean()
    assert err_on < 0.2 * err_off
    assert on.regime_starts and on.regime_starts[-1] == pytest.approx(t_id)


def test_the_compiled_and_numpy_loops_switch_alike():
    truth, t, y, _ = _sampled(1500.0, seconds=9.0)
    cfg = truth.replace(mu=950.0, frequency="track", acquire_s=6.0, omega=2 * np.pi * 0.95)
    a, b = (run_filter(cfg, t, y, horizons_s=(0.2,), backend=be) for be in ("numba", "numpy"))
    assert a.mu_identified[0][2] == pytest.approx(b.mu_identified[0][2], rel=1e-6)
    for name in ("prior_mm", "posterior_mm", "states", "ahead_mm"):
        A, B = getattr(a, name), getattr(b, name)
        np.testing.assert_allclose(A, B, rtol=1e-7, atol=1e-7 * np.nanmax(np.abs(B)), err_msg=name)


def test_predictions_ahead_use_the_model_of_their_source_frame():
    """At a fixed fundamental, no static states: the model's prediction 0.5 s ahead
    (:func:`estimator.run.filter_run.ahead_predictions`) is psi (expm(A_c 0.5) x_j), x_j the posterior state of
    its source frame and A_c the generator of the model that state belongs to: mu = 950 before the
    switch at 6 s, the identified one from there on (scipy's expm of each model's generator)."""
    from estimator import Acquisition, MembraneEstimator, run_frames
    from estimator.run.filter_run import ahead_predictions

    truth, t, y, _ = _sampled(1500.0, seconds=9.0)
    cfg = truth.replace(mu=950.0, acquire_s=6.0)
    est, acquisition, run = run_frames(cfg, t, y, new_online=Acquisition)
    (t_id, _, mu, switched), = acquisition.mu_identified
    assert switched and est.config.mu == mu
    ahead = ahead_predictions(est, t, run.states, (0.5,), omega_ref=run.omega_ref,
                              dynamics_before=acquisition.dynamics_before)[0]
    for k in (int(np.searchsorted(t, 5.0)), int(np.searchsorted(t, 6.2)), int(np.searchsorted(t, 8.0))):
        j = k - 36
        model = (cfg if t[j] < t_id else cfg.replace(mu=mu)).replace(omega=float(run.omega_ref[j, 0]))
        dyn = MembraneDynamics(model)
        x = expm(dyn.A_c * (t[k] - t[j])) @ run.states[j]
        psi = MembraneEstimator(model).psi_markers
        np.testing.assert_allclose(ahead[k], psi @ x[: dyn.n_ef], rtol=1e-7, atol=1e-7 * np.abs(ahead[k]).max())


def test_a_restart_takes_the_state_of_a_filter_run_over_the_span_at_the_found_fundamental():
    """Started 30 % off, the tracking pulls the fundamental towards the heart's (the provisional
    look at 3 s is then unclear) and the acquisition at 6 s restarts the excitation: the state there
    is that of a filter of the found fundamental run from the first frame over the same
    measurements (a separate estimator), not the oscillators' prior."""
    from estimator import Acquisition, MembraneEstimator

    truth, t, y, _ = _sampled(950.0, seconds=7.0)
    cfg = truth.replace(frequency="track", acquire_s=6.0, omega=2 * np.pi * 0.7, identify_mu=False)
    meas = list(cfg.measurement)
    est, acquisition = MembraneEstimator(cfg), Acquisition(cfg)
    for k in range(t.size):
        report = est.update(y[k, meas], None, t[k])
        if acquisition.offer(est, t[k], np.where(report.used, y[k, meas], np.nan), y[k, meas]):
            break
    assert acquisition.restart_times and 6.0 <= t[k] < 6.0 + 2 / 72
    found = 2 * np.pi * acquisition.acquisitions[-1][1].cardiac_hz
    assert abs(found / (2 * np.pi) - 1.0) < 0.05
    other = MembraneEstimator(cfg.replace(acquire_s=None, omega=found))
    for i in range(k + 1):
        other.update(y[i, meas], None, t[i])
    np.testing.assert_allclose(est.x, other.x, rtol=1e-9, atol=1e-9 * np.abs(other.x).max())
    np.testing.assert_allclose(est.P, other.P, rtol=1e-9, atol=1e-9 * np.abs(other.P).max())
    np.testing.assert_allclose(est.omega_ref, other.omega_ref, rtol=1e-12)


def test_mu_is_identified_at_the_provisional_look_and_confirmed_at_the_final_one():
    """Started at a wrong fundamental, the provisional look at 3 s is taken (beyond the 3 s
    spectrum's resolution) and identifies mu from those 3 s already: the model switches there; the
    final look at 6 s finds it again within 10 % and keeps it."""
    truth, t, y, _ = _sampled(1500.0, seconds=8.0)
    run = run_filter(truth.replace(mu=950.0, frequency="track", acquire_s=6.0, omega=2 * np.pi * 1.6), t, y,
                     horizons_s=())
    (t3, mu0, mu3, sw3), (t6, mu0_6, mu6, sw6) = run.mu_identified
    assert 3.0 <= t3 < 3.0 + 2 / 72 and 6.0 <= t6 < 6.0 + 2 / 72
    assert sw3 and mu0 == 950.0 and mu3 == pytest.approx(1500.0, rel=0.02)
    assert not sw6 and mu0_6 == mu3 and mu6 == pytest.approx(1500.0, rel=0.01)
