"""What a prediction ahead is made from, and when it is a forecast.

- :func:`lead_source_frames`: the horizon rule of the results' ``ahead_mm`` (and of every
  baseline): a prediction for frame k made from data up to ``t_k - h``;
- :func:`locked_frames`: the spec's ``locked`` of a membrane-model run;
- :func:`safe_ahead`: the fallback of predictions made while not locked.
"""

from __future__ import annotations

import warnings

import numpy as np

from formats.units import rad_s_to_hz

__all__ = ["lead_source_frames", "locked_frames", "safe_ahead", "frequency_known", "LOCK_PERIODS"]


def lead_source_frames(t: np.ndarray, horizon_s: float) -> np.ndarray:
    """For each frame k, the last frame j with ``t_j <= t_k - horizon_s`` (-1 where none).

    The rule of the results' ``ahead_mm`` ("a prediction for frame k made from data up to
    ``t_k - h``", so the actual lead ``t_k - t_j`` is at least ``h``), used by the
    estimator's predictions and by every baseline.
    """
    t = np.asarray(t, dtype=np.float64)
    return np.searchsorted(t, t - horizon_s + 1e-9, side="right") - 1


#: Leads (in cardiac periods) below which a prediction from an unlocked frame is kept: the
#: modes' motion extrapolated over a quarter of a period is better than the fallback (measured:
#: benchmarks/locked_fallback.py, 0.1 s and 0.5 s ahead).
SHORT_LEAD_PERIODS = 0.25
#: Cardiac periods after a start, an excitation restart (an acquisition) or a re-initialisation
#: during which the filter is not ``locked``: its oscillators are being learnt again.
LOCK_PERIODS = 2.0


def locked_frames(t: np.ndarray, est, omega_hz: np.ndarray) -> np.ndarray:
    """(F,) bool: the frames at which the run's predictions are forecasts (the spec's ``locked``).

    False before the cardiac fundamental is found (when it is acquired from the measurements),
    and for ``LOCK_PERIODS`` cardiac periods after the start, after each restart of the
    excitation's states (an acquisition that moved the fundamentals) and after each
    re-initialisation (a long pause, a reset on divergence). A rebin of a tracked frequency
    keeps the oscillators' phases and does not unlock.
    """
    t = np.asarray(t, dtype=np.float64)
    locked = np.ones(t.size, bool)
    if t.size == 0:
        return locked
    f = omega_hz[:, 0] if omega_hz is not None else np.full(t.size, rad_s_to_hz(est.config.omega))
    period = 1.0 / np.maximum(np.where(np.isfinite(f), f, rad_s_to_hz(est.config.omega)), 1e-3)
    locked &= frequency_known(t, est)
    window = LOCK_PERIODS * period
    for r in [x for x in est.restart_times if x is not None]:         # from the restart's own frame on
        locked &= ~((t >= r) & (t < r + window))
    for r in [t[0] - 1.0] + [x for x in est.reinit_times if x is not None]:   # from the first frame after it
        after = np.flatnonzero(t > r)
        if after.size:
            locked &= ~((t > r) & (t < t[after[0]] + window))
    return locked


def frequency_known(t: np.ndarray, est) -> np.ndarray:
    """(F,) bool: frames at which the cardiac fundamental in use was given or found."""
    t = np.asarray(t, dtype=np.float64)
    if est.config.acquire_s is None:
        return np.ones(t.size, bool)
    found = [a for a, _ in est.acquisitions]
    return t >= (found[0] if found else np.inf)


def provisional_period(t: np.ndarray, x: np.ndarray, band_hz=(0.6, 3.5)) -> float | None:
    """The period (s) of the largest autocorrelation peak of ``x`` (uniformly sampled at ``t``)
    in the cardiac band, from at least 1.5 periods of data; None when there is none."""
    x = np.asarray(x, dtype=np.float64)
    ok = np.isfinite(x)
    if ok.sum() < 16 or t[-1] - t[0] <= 0:
        return None
    x = np.where(ok, x, np.nanmean(x))
    x = x - x.mean()
    dt = (t[-1] - t[0]) / (t.size - 1)
    n = x.size
    f = np.fft.rfft(x, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[:n]
    ac = ac / np.maximum(n - np.arange(n), 1)              # unbiased: each lag's own count
    lo, hi = int(np.ceil(1.0 / (band_hz[1] * dt))), int(min(n / 1.5, 1.0 / (band_hz[0] * dt)))
    if hi <= lo + 2 or ac[0] <= 0:
        return None
    seg = ac[lo:hi + 1]
    i = int(np.argmax(seg))
    if i == 0 or i == seg.size - 1 or seg[i] < 0.3 * ac[0]:
        return None                                      # no clear peak inside the band
    a, b, c = seg[i - 1], seg[i], seg[i + 1]               # parabolic refinement of the peak
    off = 0.5 * (a - c) / (a - 2 * b + c) if (a - 2 * b + c) != 0 else 0.0
    return (lo + i + off) * dt


def safe_ahead(t: np.ndarray, ahead: np.ndarray, posterior: np.ndarray, locked: np.ndarray,
               omega_hz: np.ndarray | None, horizons_s, reinit_times=(), known: np.ndarray | None = None,
               guess_period: float = 1.0) -> np.ndarray:
    """The predictions ahead with a fallback where they were made from a frame that was not
    ``locked``: where the fundamental is ``known``, the posterior one whole number of cardiac
    periods before the predicted frame (the motion as it was, at the period found: never an
    excitation extrapolated before it is learnt); before it is known, or with less than a
    period of the segment behind, the posterior held. Leads shorter than ``SHORT_LEAD_PERIODS``
    of a period (``guess_period`` while none is known) keep the filter's prediction: over them it
    extrapolates the modes' motion, which it has, more than the excitation, which it may not."""
    out = ahead.copy()
    horizons = np.asarray(horizons_s, dtype=np.float64).reshape(-1)
    starts = np.sort(np.asarray([r for r in reinit_times if r is not None], dtype=np.float64))
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        motion = np.nanmean(posterior, axis=1)           # the whole membrane's mean deflection
    periods: dict[int, float | None] = {}

    def period_at(jk: int) -> float | None:
        if (omega_hz is not None and (known is None or known[jk]) and np.isfinite(omega_hz[jk, 0])
                and omega_hz[jk, 0] > 0):
            return 1.0 / omega_hz[jk, 0]
        block = jk // 16                                   # not known yet: from the motion so far, per block
        if block not in periods:
            seg = starts[starts < t[jk]]
            j0 = int(np.searchsorted(t, seg[-1], side="right")) if seg.size else 0
            periods[block] = provisional_period(t[j0:jk + 1], motion[j0:jk + 1])
        return periods[block]

    for h, lead in enumerate(horizons):
        j = lead_source_frames(t, lead)
        bad = np.flatnonzero((j >= 0) & ~locked[np.maximum(j, 0)] & np.isfinite(out[h]).any(axis=1))
        for k in bad:
            jk = j[k]
            src = jk
            T = period_at(jk)
            if (t[k] - t[jk]) < SHORT_LEAD_PERIODS * (T if T is not None else guess_period):
                continue        # a short lead: the filter's own extrapolation of the motion, not of the excitation
            if T is not None:
                m = np.ceil((t[k] - t[jk]) / T - 1e-9)
                tp = t[k] - m * T
                seg = starts[starts < t[jk]]
                if tp >= t[0] - 1e-9 and (not seg.size or tp > seg[-1]):
                    i = int(np.clip(np.searchsorted(t, tp), 1, t.size - 1))
                    src = min(i - 1 if abs(t[i - 1] - tp) <= abs(t[i] - tp) else i, jk)   # the nearest frame
            out[h, k] = posterior[src]
    return out
