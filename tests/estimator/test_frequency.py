"""Frequencies from measurements, against signals of known frequency."""

import numpy as np
import pytest

from estimator import dominant_omega


def test_spectral_peak_of_a_sine_with_gaps():
    t = np.arange(0, 20, 1 / 72)
    rng = np.random.default_rng(0)
    u = 3 * np.sin(2 * np.pi * 0.871 * t)[:, None] * rng.uniform(0.5, 1.5, 5) + rng.normal(0, 0.2, (t.size, 5))
    u[rng.uniform(size=u.shape) < 0.5] = np.nan
    u[100:300] = np.nan                                        # no marker at all for almost 3 s
    assert dominant_omega(t, u) / (2 * np.pi) == pytest.approx(0.871, rel=0.01)


def test_no_measurement_is_a_clear_error():
    with pytest.raises(ValueError, match="no measurement"):
        dominant_omega(np.arange(10.0), np.full((10, 3), np.nan))
