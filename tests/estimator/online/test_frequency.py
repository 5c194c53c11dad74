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




def _heartbeat_with_gaps(f, seconds=6.0, n=30, seed=0, noise=0.05):
    """Markers moving with one periodic waveform each (8 harmonics of ``f``), 5 gaps of 0.3-1.1 s
    per marker and white noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, seconds, 1 / 72)
    x = np.empty((t.size, n))
    for m in range(n):
        ph, a = rng.uniform(0, 2 * np.pi, 8), rng.uniform(0.2, 1, 8) / np.arange(1, 9)
        x[:, m] = sum(a[h] * np.cos(2 * np.pi * (h + 1) * f * t + ph[h]) for h in range(8)) + rng.normal(0, noise, t.size)
        for _ in range(5):
            s = rng.integers(0, t.size - 80)
            x[s : s + rng.integers(20, 80), m] = np.nan
    return t, x


def test_the_fundamental_is_the_harmonic_least_squares_one():
    """6 s of gappy heartbeats (data simulated at known fundamentals): the fundamental found is
    within 0.05 % of the truth (the harmonic least-squares fit; the gap-filled spectrum's peaks
    alone were up to 1.8 % off on the simulator's recordings), and it is the minimum of the
    fit's residual, which scipy's least squares on each marker gives at the same points."""
    from estimator.online.frequency import harmonic_fit_frequency

    for f, seed in ((0.653, 0), (1.1, 1), (1.6, 2)):
        t, x = _heartbeat_with_gaps(f, seed=seed)
        found = find_fundamentals(t, x).cardiac_hz
        assert abs(found - f) < 5e-4 * f, (f, found)

    def residual(f0, t, x, n_h=6):
        from scipy.linalg import lstsq

        tc = t - t[0] - 0.5 * (t[-1] - t[0])
        A = np.column_stack([np.ones_like(t)] + [g(2 * np.pi * h * f0 * tc) for h in range(1, n_h + 1)
                                                 for g in (np.cos, np.sin)])
        r = 0.0
        for m in range(x.shape[1]):
            ok = np.isfinite(x[:, m])
            v = (x[ok, m] - x[ok, m].mean()) / x[ok, m].std()
            r += float(np.sum((A[ok] @ lstsq(A[ok], v)[0] - v) ** 2))
        return r

    t, x = _heartbeat_with_gaps(0.9, seed=4, noise=0.2)
    best = harmonic_fit_frequency(t, x, 0.91, 6, width_hz=0.04)
    assert abs(best - 0.9) < 1e-3
    assert residual(best, t, x) <= min(residual(best + d, t, x) for d in (-2e-4, 2e-4))


def test_the_harmonic_fit_is_skipped_when_only_breathing_is_wanted(monkeypatch):
    """refine_cardiac=False (an acquisition that has its heart rate and looks for breathing) does
    not pay for the cardiac harmonic fit: the spectral estimate, and the fit not called."""
    import estimator.online.frequency as fq

    t, x = _heartbeat_with_gaps(0.653, seed=0)
    calls = []
    real = fq.harmonic_fit_frequency
    monkeypatch.setattr(fq, "harmonic_fit_frequency", lambda *a, **k: calls.append(1) or real(*a, **k))
    spectral = fq.find_fundamentals(t, x, refine_cardiac=False).cardiac_hz
    assert not calls
    refined = fq.find_fundamentals(t, x).cardiac_hz
    assert len(calls) == 1 and abs(refined - 0.653) < abs(spectral - 0.653)
