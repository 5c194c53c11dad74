"""Excitation frequencies from measured deflections.

:func:`find_fundamentals` finds the cardiac fundamental, and a respiratory one when the
data have it, in a stretch of measurements: the power spectrum of every marker (gaps filled
by linear interpolation, each marker normalised to unit variance, summed), then a weighted
search of each physiological band for its largest peak ``f_p``. That peak may be a
harmonic: the fundamental is the lowest ``f_p / k`` (k = 1..4) in the band at which the
spectrum has a peak of its own (a local maximum of at least 10 % of ``f_p``'s power), so a
second harmonic stronger than the first still gives the fundamental, and a sub-harmonic
where nothing is is never taken. The estimate is then refined from the power-weighted
positions of the harmonics' peaks. :func:`dominant_omega` is the plain
spectral peak of the mean deflection.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

from common.units import hz_to_rad_s
from estimator.model.bounds import CARDIAC_BAND_HZ, RESPIRATORY_BAND_HZ

__all__ = ["dominant_omega", "find_fundamentals", "harmonic_fit_frequency", "Fundamentals", "CARDIAC_BAND_HZ",
           "RESPIRATORY_BAND_HZ"]



def _mean_rows(measured: np.ndarray) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN frames
        return np.nanmean(measured, axis=1)


def dominant_omega(t: np.ndarray, measured: np.ndarray, *, min_hz: float = 0.2) -> float:
    """The angular frequency (rad/s) of the largest spectral peak above ``min_hz`` of the
    mean measured deflection.

    Parameters
    ----------
    t : ndarray of shape (F,)
        Frame times, s (the median step is taken as the sampling interval).
    measured : ndarray of shape (F, n_markers)
        Deflections, NaN where missing (frames with no measurement take the mean).
    """
    t = np.asarray(t, dtype=np.float64)
    measured = np.asarray(measured, dtype=np.float64)
    if t.size < 4:
        raise ValueError(f"a frequency needs at least 4 frames, got {t.size}")
    x = _mean_rows(measured)
    if not np.isfinite(x).any():
        raise ValueError("no measurement in any frame: no frequency can be estimated")
    x = np.where(np.isfinite(x), x, np.nanmean(x)) - np.nanmean(x)
    dt = float(np.median(np.diff(t)))
    n = 8 * x.size
    f = np.fft.rfftfreq(n, dt)
    spec = np.abs(np.fft.rfft(x, n))
    spec[f < min_hz] = 0
    return hz_to_rad_s(float(f[np.argmax(spec)]))


@dataclass(frozen=True)
class Fundamentals:
    """The fundamentals found in a stretch of measurements.

    Attributes
    ----------
    cardiac_hz : float
    respiratory_hz : float or None
        None when the respiratory band holds no clear peak.
    cardiac_share, respiratory_share : float
        The share of the signal's power at each series' harmonics (0..1).
    """

    cardiac_hz: float
    respiratory_hz: float | None
    cardiac_share: float
    respiratory_share: float


def _spectrum(t: np.ndarray, measured: np.ndarray, pad: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Frequencies and the summed normalised power spectrum of the markers (uniform resampling
    at the median step, gaps filled linearly, Hann window)."""
    dt = float(np.median(np.diff(t)))
    grid = np.arange(t[0], t[-1] + 0.5 * dt, dt)
    power = None
    win = np.hanning(grid.size)
    for m in range(measured.shape[1]):
        ok = np.isfinite(measured[:, m])
        if ok.sum() < max(8, 0.3 * t.size):
            continue
        x = np.interp(grid, t[ok], measured[ok, m])
        x = x - x.mean()
        s = x.std()
        if s <= 0:
            continue
        p = np.abs(np.fft.rfft(win * x / s, pad * grid.size)) ** 2
        power = p if power is None else power + p
    if power is None:
        raise ValueError("too few measurements to find a frequency (every marker is missing in most frames)")
    return np.fft.rfftfreq(pad * grid.size, dt), power


def _refine(f: np.ndarray, power: np.ndarray, f0: float, n_harmonics: int, tol: float) -> float:
    """The fundamental from the power-weighted positions of its harmonics' peaks (each peak
    located by a parabola through the log-power around its maximum)."""
    df = f[1] - f[0]
    num = den = 0.0
    for h in range(1, n_harmonics + 1):
        sel = np.flatnonzero(np.abs(f - h * f0) <= tol)
        if sel.size < 3:
            continue
        i = int(sel[np.argmax(power[sel])])
        if not 0 < i < f.size - 1:
            continue
        a, b, c = np.log(power[i - 1 : i + 2] + 1e-300)
        d = a - 2 * b + c
        fi = f[i] + (0.5 * (a - c) / d * df if d < 0 else 0.0)
        num += power[i] * fi / h
        den += power[i]
    return num / den if den > 0 else f0


def find_fundamentals(t: np.ndarray, measured: np.ndarray, *, cardiac_band_hz=CARDIAC_BAND_HZ,
                      respiratory_band_hz=RESPIRATORY_BAND_HZ, n_harmonics: int = 6,
                      min_respiratory_share: float = 0.05, cardiac_at_edge: str = "clip",
                      refine_cardiac: bool = True) -> Fundamentals:
    """The cardiac fundamental and, when present, the respiratory one, of measurements.

    Parameters
    ----------
    t : ndarray of shape (F,)
        Frame times, s; a few periods of each series are needed (about 4 s for a heartbeat,
        15 s for breathing).
    measured : ndarray of shape (F, n_markers)
        Deflections, NaN where missing.
    min_respiratory_share : float
        A respiratory series is reported when its first three harmonics hold at least this
        share of the power and its peak stands out of the band's median by a factor of 10.
    cardiac_at_edge : {'clip', 'raise'}
        Where the cardiac fundamental's refined peak lies outside the cardiac band (the
        spectrum only rises towards the band's edge: no peak inside it yet), ``'clip'`` reports
        the edge and ``'raise'`` raises a ValueError (the acquisition then looks again later).
    refine_cardiac : bool
        Refine the cardiac fundamental by :func:`harmonic_fit_frequency` (about 0.1 s for 30
        markers over 6 s); False for a caller that wants only the respiratory one.

    The respiratory series is looked for first; its first three harmonics are then removed
    from the spectrum before the cardiac fundamental is searched (breathing's harmonics fall
    in the heart's band).
    """
    t = np.asarray(t, dtype=np.float64)
    measured = np.asarray(measured, dtype=np.float64).reshape(t.size, -1)
    if t.size < 16:
        raise ValueError(f"finding a frequency needs at least 16 frames, got {t.size}")
    f, power = _spectrum(t, measured)
    span = t[-1] - t[0]
    res = 2.0 / span                                       # the Hann window's main lobe half-width, Hz
    total = power[f > 0.05].sum()

    def share(f0, harmonics, p):
        return float(sum(p[np.abs(f - h * f0) <= res].sum() for h in range(1, harmonics + 1)) / max(total, 1e-300))

    if cardiac_at_edge not in ("clip", "raise"):
        raise ValueError(f"cardiac_at_edge must be 'clip' or 'raise', got {cardiac_at_edge!r}")

    def search(band, harmonics, p, at_edge="clip"):
        lo, hi = band
        sel = (f >= lo) & (f <= min(hi, f[-1] / 1.5))
        if not sel.any():
            return None
        i = np.flatnonzero(sel)[int(np.argmax(p[sel]))]
        fp, pp = f[i], p[i]
        # the largest peak may be a harmonic: the lowest fp / k (k <= 4) in the band where the
        # spectrum has a peak of its own (a local maximum of at least 10 % of the largest)
        for k in (4, 3, 2, 1):
            f0 = fp / k
            if f0 < lo:
                continue
            near = np.flatnonzero(np.abs(f - f0) <= 0.25 * res)
            if near.size == 0:
                continue
            j = near[int(np.argmax(p[near]))]
            local_max = 0 < j < f.size - 1 and p[j] >= p[j - 1] and p[j] >= p[j + 1]
            if k == 1 or (local_max and p[j] >= 0.1 * pp):
                break
        f0 = _refine(f, p, f0, harmonics, 0.25 * res)
        if at_edge == "raise" and not lo <= f0 <= hi:
            raise ValueError(f"no spectral peak inside the band {band} Hz yet (the largest lies at {f0:.3g} Hz, "
                             f"beyond its edge)")
        return float(np.clip(f0, lo, hi))

    fr = search(respiratory_band_hz, 3, power) if span * respiratory_band_hz[0] >= 1.0 else None
    share_r = 0.0
    cardiac_power = power
    if fr is not None:
        band = (f >= respiratory_band_hz[0]) & (f <= respiratory_band_hz[1])
        share_r = share(fr, 3, power)
        peak = power[np.abs(f - fr) <= 0.5 * res].max()
        if span < 2.0 / fr or share_r < min_respiratory_share or not peak > 10 * np.median(power[band]):
            fr, share_r = None, 0.0
        else:
            cardiac_power = power.copy()
            for h in range(1, 4):
                cardiac_power[np.abs(f - h * fr) <= res] = 0.0
    cardiac_power = cardiac_power.copy() if cardiac_power is power else cardiac_power
    cardiac_power[f < 0.8 * cardiac_band_hz[0]] = 0.0       # breathing and drift leak below the band
    fc = search(cardiac_band_hz, n_harmonics, cardiac_power, cardiac_at_edge)
    if fc is None:
        raise ValueError(f"the cardiac band {cardiac_band_hz} Hz lies above the sampling's Nyquist frequency")
    lo, hi = cardiac_band_hz
    if refine_cardiac and lo < fc < hi:                    # (a peak clipped to the band's edge stays there)
        fc = float(np.clip(harmonic_fit_frequency(t, measured, fc, n_harmonics, fr, width_hz=0.25 * res), lo, hi))
    return Fundamentals(fc, fr, share(fc, n_harmonics, power), share_r)


def harmonic_fit_frequency(t: np.ndarray, measured: np.ndarray, f0: float, n_harmonics: int,
                           respiratory_hz: float | None = None, *, width_hz: float) -> float:
    """The fundamental within ``f0 +- width_hz`` whose harmonic series fits the measurements
    best: least squares of every marker's samples (NaN left out, no gap filled) on a mean and
    ``n_harmonics`` harmonics (with the respiratory fundamental, its first three as well),
    the residual summed over the markers, each in units of its own variance; minimised over a
    grid of steps a quarter of the narrowest harmonic's lobe (``1 / (4 n_harmonics T)``),
    then by scipy's bounded scalar search around the best point. The harmonic least-squares
    (maximum-likelihood in white noise) estimator of a periodic signal's fundamental: the
    spectrum's peaks, taken from gap-filled data under a window whose lobe is ``2 / T`` wide,
    move with the pattern of the gaps (on the simulator's paper recording, 0.6411 Hz for
    0.653 after 6 s)."""
    t = np.asarray(t, dtype=np.float64)
    x = np.asarray(measured, dtype=np.float64).reshape(t.size, -1)
    span = float(t[-1] - t[0])
    ok = np.isfinite(x)
    n_basis = 1 + 2 * n_harmonics + (6 if respiratory_hz is not None else 0)
    keep = ok.sum(axis=0) >= max(8, 0.3 * t.size, 2 * n_basis)
    v = np.where(ok, x, 0.0)[:, keep]
    ok = ok[:, keep].astype(np.float64)
    n = ok.sum(axis=0)
    mean = v.sum(axis=0) / np.maximum(n, 1)
    sd = np.sqrt(np.maximum((ok * (v - mean) ** 2).sum(axis=0) / np.maximum(n, 1), 0.0))
    good = sd > 0
    if not good.any() or span <= 0 or width_hz <= 0:
        return float(f0)
    v, ok = (ok * (v - mean) / np.where(good, sd, 1.0))[:, good], ok[:, good]   # each marker in units of its sd
    vv = (v * v).sum(axis=0)
    tc = t - t[0] - 0.5 * span

    def cost(f):
        w = 2 * np.pi * f * tc
        parts = [np.ones_like(tc)]
        for h in range(1, n_harmonics + 1):
            parts += [np.cos(h * w), np.sin(h * w)]
        if respiratory_hz is not None:
            wr = 2 * np.pi * respiratory_hz * tc
            for h in range(1, 4):
                parts += [np.cos(h * wr), np.sin(h * wr)]
        A = np.stack(parts, axis=1)                                  # (F, p)
        G = np.tensordot(ok[:, :, None] * A[:, None, :], A, axes=([0], [0]))   # each marker's normal equations
        b = v.T @ A                                                  # (markers, p)
        coef = np.linalg.solve(G + 1e-12 * np.eye(A.shape[1]), b[:, :, None])[:, :, 0]
        return float((vv - (b * coef).sum(axis=1)).sum())

    step = 1.0 / (4 * n_harmonics * span)
    grid = f0 + np.arange(-np.ceil(width_hz / step), np.ceil(width_hz / step) + 1) * step
    grid = grid[grid > 0]
    costs = [cost(f) for f in grid]
    i = int(np.argmin(costs))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    if hi <= lo:
        return float(grid[i])
    best = minimize_scalar(cost, bounds=(lo, hi), method="bounded", options={"xatol": 1e-6})
    return float(best.x) if best.success and best.fun <= costs[i] else float(grid[i])
