"""The model's bounds and checks (estimator/bounds.py): every wrong field is named, and the
numbers where float64 or memory would fail are refused at the model, not deep in the filter."""

import numpy as np
import pytest

from estimator import ModelParams


@pytest.mark.parametrize(
    "field, value, match",
    [("M", 0, "M must be"), ("N", -1, "N must be"), ("mu", 0.0, "mu must be"), ("rho", -1.0, "rho must be"),
     ("d", -0.1, "d must be"), ("omega", 0.0, "omega must be"), ("sigma_v_mm", 0.0, "sigma_v_mm"),
     ("method", "ekf", "method must be"), ("n_tp", -1, "n_tp"), ("mu", float("nan"), "mu must be"),
     ("window_s", 0.5, "window_s"), ("gate_probability", 1.0, "gate_probability"),
     ("setpoint_warmup_periods", -1.0, "setpoint_warmup_periods")],
)
def test_bad_parameters_name_themselves(field, value, match):
    with pytest.raises(ValueError, match=match):
        ModelParams(**{field: value})


def test_numbers_and_orders_outside_the_finite_range_are_refused():
    """Where the squares and products of the filter would overflow float64, or the state would
    not fit: a clear error naming the parameter (no OverflowError, no MemoryError)."""
    for name in ("sigma_w", "sigma_v_mm", "sigma_theta", "sigma_omega", "sigma_omega_rate", "mu", "d", "rho"):
        with pytest.raises(ValueError, match=name):
            ModelParams(**{name: 1e300})
    with pytest.raises(ValueError, match="n_tp = 100000 is beyond"):
        ModelParams(n_tp=100000)
    with pytest.raises(ValueError, match=r"about \d+ states: its covariance alone is"):
        ModelParams(M=12, N=12, n_tp=40, n_te=3)
    big = ModelParams(sigma_w=1e9, sigma_v_mm=1e6, sigma_theta=1e9, mu=1e12, rho=1e12)   # the limits themselves
    assert np.isfinite(big.sigma_w ** 2 * big.mu ** 2)
