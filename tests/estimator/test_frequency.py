"""Frequencies from measurements, against signals of known frequency."""

import numpy as np
import pytest

from estimator import dominant_omega, find_fundamentals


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


# ------------------------------------------------------------------ fundamentals
def _series(t, parts, n=6, seed=0, missing=0.4):
    """Markers that see the sum of ``(amplitude, frequency_hz, phase)`` sinusoids, with gaps."""
    rng = np.random.default_rng(seed)
    sig = sum(a * np.sin(2 * np.pi * f * t + p) for a, f, p in parts)
    u = sig[:, None] * rng.uniform(0.5, 1.5, n) + rng.normal(0, 0.05, (t.size, n))
    u[rng.uniform(size=u.shape) < missing] = np.nan
    return u


def test_fundamental_when_the_second_harmonic_is_stronger():
    t = np.arange(0, 8, 1 / 72)
    u = _series(t, [(0.5, 1.2, 0.0), (1.0, 2.4, 1.0), (0.3, 3.6, 0.2)])
    found = find_fundamentals(t, u)
    assert found.cardiac_hz == pytest.approx(1.2, rel=0.01)
    assert found.respiratory_hz is None


def test_no_subharmonic_is_taken():
    t = np.arange(0, 8, 1 / 72)
    u = _series(t, [(1.0, 1.5, 0.0), (0.4, 3.0, 0.5)])
    assert find_fundamentals(t, u).cardiac_hz == pytest.approx(1.5, rel=0.01)


def test_respiration_and_heartbeat():
    """Breathing the largest peak, the heart about 5x faster with its second harmonic as strong as
    its first (the held-out in-vivo data's description)."""
    t = np.arange(0, 20, 1 / 50)
    u = _series(t, [(3.0, 0.25, 0.0), (0.6, 0.3 * 1.25 / 0.3, 0.4), (0.6, 2.5, 1.1), (0.2, 3.75, 0.3)])
    found = find_fundamentals(t, u)
    assert found.respiratory_hz == pytest.approx(0.25, rel=0.01)
    assert found.cardiac_hz == pytest.approx(1.25, rel=0.01)
    assert found.respiratory_share > 0.5


def test_a_peak_beyond_the_bands_edge_is_clipped_or_refused():
    """A 0.5 Hz motion (below the cardiac band's 0.6 Hz) over 6 s: the cardiac search's largest
    value is at the band's edge, and its refined peak beyond it. 'clip' reports the edge (the
    default), 'raise' says there is no peak in the band; a 0.9 Hz heart is found either way."""
    t = np.arange(0, 6, 1 / 72)
    slow = _series(t, [(3.0, 0.5, 0.0)])
    assert find_fundamentals(t, slow).cardiac_hz == pytest.approx(0.6)
    with pytest.raises(ValueError, match="no spectral peak inside the band"):
        find_fundamentals(t, slow, cardiac_at_edge="raise")
    heart = _series(t, [(3.0, 0.9, 0.0), (1.0, 1.8, 0.4)])
    assert find_fundamentals(t, heart, cardiac_at_edge="raise").cardiac_hz == pytest.approx(0.9, rel=0.01)
    with pytest.raises(ValueError, match="cardiac_at_edge"):
        find_fundamentals(t, heart, cardiac_at_edge="nearest")


# ------------------------------------------------------------------ tracking


