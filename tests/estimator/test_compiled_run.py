"""The compiled backend of the frame loop (estimator/compiled_run.py) equals the frame-by-frame numpy
backend on the same data."""

import numpy as np
import pytest

from estimator import kernel, run_filter

from .test_kernel import _scenario

pytestmark = pytest.mark.skipif(not kernel.HAVE_NUMBA, reason="numba is not installed: the numpy path runs alone")


@pytest.mark.parametrize("kw", [{}, {"gate_probability": 0.99}, {"method": "setpoint", "sigma_w": 3.0},
                                {"frequency": "track", "omega_bin": 0.0005},
                                {"frequency": "track", "acquire_s": 4.0, "n_tr": 1, "sigma_omega_rate": 0.0},
                                {"frame_states": True, "rest_offsets": True, "sigma_static": 0.01},
                                {"frame_states": True, "frequency": "track", "gate_probability": 0.999}])
def test_whole_run_equals_the_numpy_path(kw):
    cfg, t, u = _scenario(**kw)
    if "gate_probability" in kw:
        u[200, list(cfg.measurement)[:3]] = 12.0              # three gross outliers for the gate
    a = run_filter(cfg, t, u, horizons_s=(0.05, 0.2), keep_covariance=True, backend="numba")
    b = run_filter(cfg, t, u, horizons_s=(0.05, 0.2), keep_covariance=True, backend="numpy")
    for name in ("prior_mm", "prior_std_mm", "posterior_mm", "posterior_std_mm", "ahead_mm", "states", "alpha_cov",
                 "log_likelihood", "omega_hz", "omega_std_hz", "omega_ref"):
        A, B = getattr(a, name), getattr(b, name)
        np.testing.assert_allclose(A, B, rtol=1e-9, atol=1e-9 * np.nanmax(np.abs(B)), err_msg=name)
    np.testing.assert_array_equal(a.used, b.used)
    np.testing.assert_array_equal(a.rejected, b.rejected)
    if "gate_probability" in kw:
        assert a.rejected[200].sum() >= 3

