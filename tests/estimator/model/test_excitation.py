"""The Fourier fit of Eq. (13) against numpy's least squares."""

import numpy as np
import pytest

from estimator import SlidingFourierFit, coefficients_to_state, fourier_design, state_to_coefficients


def test_sliding_fit_equals_lstsq_over_the_window():
    omega, n_tp, window = 2 * np.pi * 1.1, 3, 2.5
    rng = np.random.default_rng(0)
    theta = rng.normal(size=(2, 2 * n_tp + 1))
    fit = SlidingFourierFit(2, n_tp, omega, window, ridge=0.0)
    ts = np.cumsum(rng.uniform(0.005, 0.03, 600))  # irregular time stamps
    ps = fourier_design(ts, n_tp, omega) @ theta.T + 0.1 * rng.normal(size=(ts.size, 2))
    for i, (t, p) in enumerate(zip(ts, ps)):
        fit.add(t, p)
        if i in (150, 333, 599):
            keep = ts[: i + 1] >= t - window
            ref = np.linalg.lstsq(fourier_design(ts[: i + 1][keep], n_tp, omega), ps[: i + 1][keep], rcond=None)[0]
            np.testing.assert_allclose(fit.coefficients(), ref.T, rtol=1e-9, atol=1e-10)
            assert len(fit) == keep.sum()
    np.testing.assert_allclose(fit.coefficients(), theta, atol=0.05)


def test_short_window_fits_the_mean_only():
    fit = SlidingFourierFit(1, 2, 2 * np.pi, 1.0)
    for t in np.arange(0, 0.5, 0.01):
        fit.add(t, [3.0 + np.sin(2 * np.pi * t)])
    theta = fit.coefficients()
    assert theta[0, 0] == pytest.approx(np.mean(3.0 + np.sin(2 * np.pi * np.arange(0, 0.5, 0.01))))
    np.testing.assert_array_equal(theta[0, 1:], 0.0)


def test_window_shorter_than_a_period_is_refused():
    with pytest.raises(ValueError, match="at least one period"):
        SlidingFourierFit(1, 2, 2 * np.pi, 0.5)


def test_state_coefficient_round_trip():
    theta = np.random.default_rng(1).normal(size=(3, 9))
    z = coefficients_to_state(theta, 1.234, 5.0)
    np.testing.assert_allclose(state_to_coefficients(z, 1.234, 5.0, 3), theta, atol=1e-12)
