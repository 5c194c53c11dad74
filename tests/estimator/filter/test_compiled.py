"""The compiled backend of the frame loop (estimator/compiled_run.py) equals the frame-by-frame numpy
backend on the same data."""

import numpy as np
import pytest

from estimator import run_filter
from estimator.filter import kernel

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



def test_tracked_frequency_held_at_its_band_edge_equals_the_numpy_path(monkeypatch):
    """A heart slower than the cardiac band: the tracked fundamental runs to the band's lower
    edge and is held there (the rebin clamps it) frame after frame. The compiled run keeps it
    there without returning to Python each time, and gives the numpy path's numbers."""
    from estimator import MembraneEstimator
    from estimator.filter import kernel_run as kr

    # started at 0.51 Hz: the grid point nearest the band's edge (0.48 Hz) lies outside the band
    cfg, t, _ = _scenario(F=1000, frequency="track", sigma_omega=0.1, omega=2 * np.pi * 0.51)
    rng = np.random.default_rng(1)
    r = np.asarray(cfg.marker_r_mm)
    u = 6 * np.sin(2 * np.pi * 0.4 * t)[:, None] * (1 - (r / 60) ** 2)[None, :] + rng.normal(0, 0.1, (t.size, r.size))
    u[rng.uniform(size=u.shape) < 0.5] = np.nan
    calls = []
    real = kr.run_chunk
    monkeypatch.setattr(kr, "run_chunk", lambda *a: calls.append(1) or real(*a))
    a = run_filter(cfg, t, u, horizons_s=(), backend="numba")
    b = run_filter(cfg, t, u, horizons_s=(), backend="numpy")
    lo = MembraneEstimator(cfg).rebin_band(0)[0]
    at_edge = np.flatnonzero(a.omega_ref[:, 0] == lo)
    assert at_edge.size > 100                                   # held at the edge for most of the run
    assert len(calls) < at_edge.size / 10       # ... without a return to Python per rebin (480 returns before)
    for name in ("prior_mm", "prior_std_mm", "posterior_mm", "states", "omega_hz", "omega_ref"):
        A, B = getattr(a, name), getattr(b, name)
        np.testing.assert_allclose(A, B, rtol=1e-9, atol=1e-9 * np.nanmax(np.abs(B)), err_msg=name)


def test_a_start_far_outside_the_band_runs_and_equals_the_numpy_path():
    """A tracked fundamental started at 1e-29 Hz (found by the app's option fuzzing): its grid of
    reference frequencies made indices of 1e30 to reach the band, and the compiled run stopped
    with an OverflowError. The grid is now that of the band's edge: the run ends, and both paths
    give the same numbers."""
    cfg, t, u = _scenario(F=300, frequency="track", omega=2 * np.pi * 2.3e-29)
    a = run_filter(cfg, t, u, horizons_s=(0.1,), backend="numba")
    b = run_filter(cfg, t, u, horizons_s=(0.1,), backend="numpy")
    for name in ("prior_mm", "posterior_mm", "states", "omega_hz", "omega_ref"):
        A, B = getattr(a, name), getattr(b, name)
        np.testing.assert_allclose(A, B, rtol=1e-9, atol=1e-9 * np.nanmax(np.abs(B)), err_msg=name)
    assert np.isfinite(a.posterior_mm).all()


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_read_out_markers_equal_the_full_run_there_and_nan_elsewhere(backend):
    """``read_out`` (a fit's held-out score reads only the markers it leaves out): the prior and
    posterior at those markers are the numpy path's full run's, every other marker is NaN, and
    the filter itself (states, likelihood) is untouched."""
    cfg, t, u = _scenario(frequency="track", frame_states=True)
    markers = [1, 4, 7, cfg.n_markers - 1]
    full = run_filter(cfg, t, u, horizons_s=(), backend="numpy")
    part = run_filter(cfg, t, u, horizons_s=(), backend=backend, read_out=markers[::-1])
    others = np.setdiff1d(np.arange(cfg.n_markers), markers)
    for name in ("prior_mm", "prior_std_mm", "posterior_mm", "posterior_std_mm"):
        A, B = getattr(part, name), getattr(full, name)
        np.testing.assert_allclose(A[:, markers], B[:, markers], rtol=1e-9, atol=1e-9 * np.abs(B).max(), err_msg=name)
        assert np.isnan(A[:, others]).all(), name
    np.testing.assert_allclose(part.states, full.states, rtol=1e-9, atol=1e-9 * np.abs(full.states).max())
    np.testing.assert_allclose(part.log_likelihood, full.log_likelihood, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("bad", [[], [0, 0], [-1], [10**6], [0.5], [[0, 1]]])
def test_read_out_rejects_what_is_not_distinct_marker_indices(bad):
    cfg, t, u = _scenario(F=50)
    with pytest.raises(ValueError, match="read_out"):
        run_filter(cfg, t, u, horizons_s=(), read_out=bad)
