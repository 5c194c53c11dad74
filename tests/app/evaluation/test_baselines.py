"""The per-point baselines against straightforward reference implementations."""

import numpy as np
import pytest

from app.evaluation.baselines import autoregressive, fourier, last_value, mean_value
from app.pipeline import marker_geometry
from estimator import fourier_design
from formats import load_tracks

from ...conftest import HEART_PHANTOM


def _series(F=300, M=3, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(F) / 50.0
    x = np.stack([2 * np.sin(2 * np.pi * 1.1 * t + p) + 0.5 * np.cos(4 * np.pi * 1.1 * t) for p in (0, 1, 2)], 1)
    x = x + rng.normal(0, 0.05, x.shape)
    x[rng.uniform(size=x.shape) < 0.3] = np.nan  # gaps, as occlusions leave them
    return t, x


def test_last_and_mean_value_against_loops():
    t, x = _series()
    h = (0.02, 0.1)
    lv, mv = last_value(t, x, h), mean_value(t, x, h)
    for hi, lead in enumerate(h):
        for k in range(0, 300, 7):
            for m in range(3):
                past = [i for i in range(300) if t[i] <= t[k] - lead + 1e-9 and np.isfinite(x[i, m])]
                ref_lv = x[past[-1], m] if past else np.nan
                ref_mv = np.mean(x[past, m]) if past else np.nan
                np.testing.assert_allclose(lv[hi, k, m], ref_lv, equal_nan=True)
                np.testing.assert_allclose(mv[hi, k, m], ref_mv, equal_nan=True, rtol=1e-9)


def test_fourier_baseline_against_lstsq():
    t, x = _series()
    omega, n_h, periods = 2 * np.pi * 1.1, 2, 2.0
    pred = fourier(t, x, (0.1,), omega=omega, n_harmonics=n_h, window_periods=periods, ridge=0.0)
    window = periods * 2 * np.pi / omega
    for k in (150, 222, 299):
        j = np.searchsorted(t, t[k] - 0.1 + 1e-9, side="right") - 1
        m = 1
        last = np.flatnonzero((t <= t[j]) & np.isfinite(x[:, m]))[-1]   # the window ends at the newest sample
        sel = np.flatnonzero((t <= t[last]) & (t >= t[last] - window) & np.isfinite(x[:, m]))
        theta = np.linalg.lstsq(fourier_design(t[sel], n_h, omega), x[sel, m], rcond=None)[0]
        assert pred[0, k, m] == pytest.approx(fourier_design(t[k], n_h, omega)[0] @ theta, abs=1e-7)


def test_autoregressive_baseline_predicts_an_ar2_process():
    # x_k = 1.6 x_k-1 - 0.8 x_k-2 + e: the 1-step prediction error approaches the noise level
    rng = np.random.default_rng(3)
    n = 1500
    x = np.zeros(n)
    for k in range(2, n):
        x[k] = 1.6 * x[k - 1] - 0.8 * x[k - 2] + rng.normal(0, 0.1)
    t = np.arange(n) / 100.0
    pred = autoregressive(t, x[:, None], (0.01,), order=2, window=400, ridge=0.0)
    e = (pred[0, 500:, 0] - x[500:])
    assert np.sqrt(np.nanmean(e**2)) < 0.11
    ideal = 1.6 * x[499:-1] - 0.8 * x[498:-2]
    np.testing.assert_allclose(pred[0, 500:, 0], ideal, atol=0.05)


def test_last_value_on_the_heart_phantom():
    """On the real phantom, the last-value baseline one sample ahead is the mean absolute first
    difference of the measurements (an independent computation)."""
    if not HEART_PHANTOM.is_file():
        pytest.fail(f"heart-phantom data absent at {HEART_PHANTOM} (set MEMBRANE_SHARED to the shared/ folder)")
    u = marker_geometry(load_tracks(HEART_PHANTOM)).measured_mm
    t = np.arange(u.shape[0]) / 25.0
    pred = last_value(t, u, (1 / 25.0,))[0]
    ref = np.mean(np.abs(np.diff(u[599:], axis=0)))
    assert np.mean(np.abs(pred[600:] - u[600:])) == pytest.approx(ref, rel=1e-9)
