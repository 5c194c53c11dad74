"""Identification of the point model (estimator.points.fit) on data simulated from known parameters."""

import numpy as np
import pytest
from scipy.signal import lfilter

from estimator.points.fit import fit_points
from estimator.points.run import run_points

DT = 0.04


def _simulate(F=1000, seed=0):
    """Three points, two latent components: a heartbeat of 3 harmonics at 1.25 Hz, breathing at
    0.2 Hz, each with an AR residual, mixed into the 9 coordinates, plus white noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(F) * DT
    w = 2 * np.pi * 1.25 * t
    c1 = 2.0 * np.cos(w) + 0.8 * np.sin(2 * w + 0.4) + 0.3 * np.cos(3 * w - 1.0) + 1.5 * np.sin(2 * np.pi * 0.2 * t)
    c2 = 0.9 * np.sin(w + 0.7) + 0.4 * np.cos(2 * w) + 0.6 * np.cos(2 * np.pi * 0.2 * t + 0.3)
    sig = (0.05, 0.04)
    e1 = lfilter([1.0], [1.0, -0.9, 0.3], rng.normal(scale=sig[0], size=F))
    e2 = lfilter([1.0], [1.0, -0.7], rng.normal(scale=sig[1], size=F))
    mix = np.linalg.qr(rng.normal(size=(9, 2)))[0]
    noise = 0.01
    Y = np.column_stack([c1 + e1, c2 + e2]) @ mix.T + rng.normal(scale=noise, size=(F, 9))
    pos = Y.reshape(F, 3, 3) + np.array([[10.0, 0, 50], [0, 10.0, 50], [-10.0, 0, 50]])
    a1, a2 = 0.9, -0.3                                   # stationary variances (closed forms of AR(2), AR(1))
    var_ar = ((1 - a2) * sig[0] ** 2 / ((1 + a2) * ((1 - a2) ** 2 - a1 ** 2)), sig[1] ** 2 / (1 - 0.7 ** 2))
    return t, pos, sig, noise, var_ar


@pytest.fixture(scope="module")
def fitted():
    t, pos, sig, noise, var_ar = _simulate()
    fit = fit_points(t, pos, (0, 1, 2), train_until_s=30.0, fit_horizons_s=(DT, 0.4), log=lambda m: None)
    return t, pos, sig, noise, var_ar, fit


def test_frequencies_orders_and_components_are_recovered(fitted):
    t, pos, sig, noise, var_ar, fit = fitted
    m = fit.model
    assert abs(m.f_cardiac_hz - 1.25) < 0.003
    assert m.f_resp_hz is not None and abs(m.f_resp_hz - 0.2) < 0.005
    assert m.n_tr >= 1 and m.n_tp >= 3
    assert m.n_components == 2
    assert 1 <= m.p <= 8


def test_predictions_reach_the_noise_floor_of_the_simulated_model(fitted):
    """Scored after the training span against the truth's own unpredictable part: one frame
    ahead, the AR innovations and the white noise; 0.4 s ahead, at most the residuals' variance."""
    t, pos, sig, noise, var_ar, fit = fitted
    run = run_points(fit.model, t, pos, horizons_s=(DT, 0.4))
    score = t >= 30.0
    e1 = np.sqrt((((run.ahead_mm[0] - pos)[score]) ** 2).sum(-1).mean())
    e10 = np.sqrt((((run.ahead_mm[1] - pos)[score]) ** 2).sum(-1).mean())
    floor1 = np.sqrt(sig[0] ** 2 + sig[1] ** 2 + 9 * noise ** 2) / np.sqrt(3)      # per point (3 points)
    floor10 = np.sqrt(sum(var_ar) + 9 * noise ** 2) / np.sqrt(3)
    assert e1 < 1.5 * floor1, (e1, floor1)
    assert e10 < 1.3 * floor10, (e10, floor10)


def test_an_unmeasured_point_is_read_out_through_the_components():
    t, pos, *_ = _simulate(seed=1)
    fit = fit_points(t, pos, (1, 2), train_until_s=30.0, log=lambda m: None)
    run = run_points(fit.model, t, pos, horizons_s=())
    score = t >= 30.0
    # the regression of point 0 on the two others' coordinates (fitted on the training span) as the reference
    tr = ~score
    A = np.column_stack([pos[tr, 1:].reshape(tr.sum(), -1), np.ones(tr.sum())])
    coef, *_ = np.linalg.lstsq(A, pos[tr, 0], rcond=None)
    reg = np.column_stack([pos[score, 1:].reshape(score.sum(), -1), np.ones(score.sum())]) @ coef
    e_reg = np.sqrt(((reg - pos[score, 0]) ** 2).sum(-1).mean())
    e_mod = np.sqrt(((run.posterior_mm[score, 0] - pos[score, 0]) ** 2).sum(-1).mean())
    assert e_mod < 1.2 * e_reg, (e_mod, e_reg)


def test_bad_fit_requests_are_named():
    t, pos, *_ = _simulate(F=300)
    with pytest.raises(ValueError, match="objective"):
        fit_points(t, pos, (0,), objective="bogus")
    with pytest.raises(ValueError, match="at least 50"):
        fit_points(t, pos, (0,), train_until_s=1.0)
    with pytest.raises(ValueError, match="measurement markers"):
        fit_points(t, pos, (5,))
    with pytest.raises(ValueError, match="max_evaluations"):
        fit_points(t, pos, (0,), max_evaluations=0)
    with pytest.raises(ValueError, match="horizons"):
        fit_points(t, pos, (0,), fit_horizons_s=(1e6,))
