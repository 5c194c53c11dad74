"""What a prediction ahead is made from, and when it is a forecast.

- :func:`lead_source_frames`: the horizon rule of the results' ``ahead_mm`` (and of every
  baseline): a prediction for frame k made from data up to ``t_k - h``;
- :func:`locked_frames`: the spec's ``locked`` of a membrane-model run;
- :func:`safe_ahead`: the fallback of predictions made while not locked.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from common.units import rad_s_to_hz
from estimator.filter.kernel import HAVE_NUMBA

if HAVE_NUMBA:
    from numba import njit

__all__ = ["RunHistory", "lead_source_frames", "locked_frames", "safe_ahead", "safe_ahead_last", "frequency_known",
           "regime_starts", "LOCK_PERIODS"]


@dataclass(frozen=True)
class RunHistory:
    """What happened to a run's filter that its predictions ahead and ``locked`` depend on.

    Attributes
    ----------
    config : MembraneConfig
        The model the run started with.
    acquired_at : tuple of float
        The times of the acquisitions that found the fundamentals.
    restart_times, restart_learnt_from : tuple of float
        Each restart of the excitation's states, and when what it restarted with began learning.
    reinit_times : tuple of float
        The last update before each re-initialisation (a long pause, a reset).
    """

    config: object
    acquired_at: tuple = ()
    restart_times: tuple = ()
    restart_learnt_from: tuple = ()
    reinit_times: tuple = ()

    @classmethod
    def of(cls, config, est, online=None) -> RunHistory:
        """The history of a run of ``config`` that ended with the estimator ``est`` and the
        acquisition ``online`` (None: none)."""
        if online is None:
            return cls(config, reinit_times=tuple(est.reinit_times))
        return cls(config, tuple(a for a, _ in online.acquisitions), tuple(online.restart_times),
                   tuple(online.restart_learnt_from), tuple(est.reinit_times))


def lead_source_frames(t: np.ndarray, horizon_s: float) -> np.ndarray:
    """For each frame k, the last frame j with ``t_j <= t_k - horizon_s`` (-1 where none).

    The rule of the results' ``ahead_mm`` ("a prediction for frame k made from data up to
    ``t_k - h``", so the actual lead ``t_k - t_j`` is at least ``h``), used by the
    estimator's predictions and by every baseline.
    """
    t = np.asarray(t, dtype=np.float64)
    return np.searchsorted(t, t - horizon_s + 1e-9, side="right") - 1


#: Leads (in cardiac periods) below which a prediction from an unlocked frame is kept when the
#: run has too little past to score the two predictions against each other (see :func:`safe_ahead`).
SHORT_LEAD_PERIODS = 0.25
#: The past a run needs behind a prediction to score the filter against the fallback: a cardiac
#: period of predicted frames (and at least 5), so that the scores average over the beat's phases
#: (a shorter window follows the filter's transient after an acquisition on a drifting heart rate;
#: the measurements are in the changelog).
MIN_SCORED_PERIODS = 1.0
#: Cardiac periods after a start, an excitation restart (an acquisition) or a re-initialisation
#: during which the filter is not ``locked``: its oscillators are being learnt again.
LOCK_PERIODS = 2.0


def locked_frames(t: np.ndarray, history: RunHistory, omega_hz: np.ndarray) -> np.ndarray:
    """(F,) bool: the frames at which the run's predictions are forecasts (the spec's ``locked``).

    False before the cardiac fundamental is found (when it is acquired from the measurements),
    and for ``LOCK_PERIODS`` cardiac periods after the start, after each restart of the
    excitation's states (an acquisition that moved the fundamentals or ``mu``; counted from the
    start of the span it re-filtered, where it did) and after each re-initialisation (a long pause, a reset on divergence). A rebin of a tracked frequency
    keeps the oscillators' phases and does not unlock.
    """
    t = np.asarray(t, dtype=np.float64)
    locked = np.ones(t.size, bool)
    if t.size == 0:
        return locked
    f0 = rad_s_to_hz(history.config.omega)
    f = omega_hz[:, 0] if omega_hz is not None else np.full(t.size, f0)
    period = 1.0 / np.maximum(np.where(np.isfinite(f), f, f0), 1e-3)
    locked &= frequency_known(t, history)
    window = LOCK_PERIODS * period
    # from the restart's own frame on, until LOCK_PERIODS after what it restarted with began
    # learning: the restart itself, or the span's start where the span was re-filtered
    learnt = history.restart_learnt_from or history.restart_times
    for r, r0 in zip(history.restart_times, learnt):
        if r is not None:
            locked &= ~((t >= r) & (t < (r if r0 is None else r0) + window))
    for r in [t[0] - 1.0] + [x for x in history.reinit_times if x is not None]:   # from the first frame after it
        after = np.flatnonzero(t > r)
        if after.size:
            locked &= ~((t > r) & (t < t[after[0]] + window))
    return locked


def regime_starts(history: RunHistory) -> tuple[float, ...]:
    """The times from which a run's predictions start afresh, sorted: each restart of the
    excitation's states (an acquisition; the posterior of that frame is the new regime's) and
    the first instant after each re-initialisation (a long pause, a reset)."""
    starts = [float(r) for r in history.restart_times if r is not None]
    starts += [float(np.nextafter(r, np.inf)) for r in history.reinit_times if r is not None]
    return tuple(sorted(starts))


def frequency_known(t: np.ndarray, history: RunHistory) -> np.ndarray:
    """(F,) bool: frames at which the cardiac fundamental in use was given or found."""
    t = np.asarray(t, dtype=np.float64)
    if history.config.acquire_s is None:
        return np.ones(t.size, bool)
    found = list(history.acquired_at)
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


def safe_ahead(t: np.ndarray, ahead: np.ndarray, posterior: np.ndarray, locked: np.ndarray | None,
               omega_hz: np.ndarray | None, horizons_s, reinit_times=(), known: np.ndarray | None = None,
               guess_period: float = 1.0, restart_times=()) -> np.ndarray:
    """The predictions ahead, combined with a fallback where they were made from a frame that was
    not ``locked``; ``locked=None``: at every frame (what the runs do,
    :func:`estimator.run.filter_run.ahead_and_lock`: combined, they beat the filter's own in locked stretches too).

    The fallback is the motion as it was: where the fundamental is ``known``, the posterior one
    whole number of cardiac periods before the predicted frame (never an excitation
    extrapolated before it is learnt); before it is known, from a provisional period of the
    motion so far (:func:`provisional_period`); with less than a period of the segment behind,
    the posterior held.

    Which of the two a prediction from an unlocked frame ``j`` is, is decided from the run's own
    past, causally. Over the last period of predicted frames up to ``j`` whose predictions were
    made since the last restart of the excitation (``restart_times``) or re-initialisation
    (``reinit_times``), each prediction's mean squared difference from the posterior there is
    taken: the filter's own prediction at that lead, and the fallback made at the period known
    at ``j`` (where it was a period before, when it is one here). The result is the two combined
    with weights inverse to those errors (Bates and Granger 1969): the filter's prediction where
    it has been following the motion at that lead, the motion a period before where it has not.
    A lead of one frame is the filter's own prior (the results' ``prior_mm``) and is kept.
    With less than ``MIN_SCORED_PERIODS`` periods scored (just after a restart), it is the
    motion a period before; while no period is known, the filter's prediction for leads under
    ``SHORT_LEAD_PERIODS`` of ``guess_period`` (it extrapolates the modes' motion) and the
    posterior held beyond (measured: benchmarks/locked_fallback.py).
    """
    out = ahead.copy()
    horizons = np.asarray(horizons_s, dtype=np.float64).reshape(-1)
    starts = np.sort(np.asarray([r for r in reinit_times if r is not None], dtype=np.float64))
    regimes = np.sort(np.asarray([r for r in (*reinit_times, *restart_times) if r is not None], dtype=np.float64))
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        motion = np.nanmean(posterior, axis=1)           # the whole membrane's mean deflection
    periods: dict[int, float | None] = {}

    def provisional_at(jk: int) -> float | None:
        """The period before the fundamental is known: from the motion so far, per block of frames."""
        block = jk // 16
        if block not in periods:
            seg = starts[starts < t[jk]]
            j0 = int(np.searchsorted(t, seg[-1], side="right")) if seg.size else 0
            periods[block] = provisional_period(t[j0:jk + 1], motion[j0:jk + 1])
        return periods[block]

    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    for h, lead in enumerate(horizons):
        j = lead_source_frames(t, lead)
        unlocked = True if locked is None else ~locked[np.maximum(j, 0)]
        bad = np.flatnonzero((j >= 0) & unlocked & np.isfinite(out[h]).any(axis=1))
        bad = bad[t[bad] - t[j[bad]] >= 1.5 * dt]          # one frame ahead: the filter's own prior, kept
        if not bad.size:
            continue
        d = ahead[h] - posterior                                 # the filter's own errors, summed per frame
        ok = np.isfinite(d)
        sq_filter, n_filter = np.where(ok, d * d, 0.0).sum(axis=1), ok.sum(axis=1).astype(np.float64)
        known_period = np.full(bad.size, np.nan)          # 1 / the fundamental where it is known ...
        has = np.zeros(bad.size, bool)
        if omega_hz is not None:
            f0 = omega_hz[j[bad], 0]
            has = np.isfinite(f0) & (f0 > 0) & (True if known is None else known[j[bad]])
            known_period[has] = 1.0 / f0[has]
        for q in np.flatnonzero(~has):                    # ... else the motion's so far
            T = provisional_at(int(j[bad[q]]))
            known_period[q] = np.nan if T is None else T
        _combine(t, j, bad, known_period, float(guess_period), float(lead), dt, starts, regimes, posterior,
                 ahead[h], sq_filter, n_filter, out[h], MIN_SCORED_PERIODS, SHORT_LEAD_PERIODS)
    return out


def safe_ahead_last(t: np.ndarray, model: np.ndarray, posterior: np.ndarray, lead: float, dt: float,
                    period: float | None, guess_period: float, reinit_times=(), restart_times=()) -> np.ndarray:
    """:func:`safe_ahead`'s prediction made at the last frame of a run so far (a live run,
    :class:`estimator.run.live.LiveFilter`), the same as the whole run's where the frames given
    reach far enough back (a few cardiac periods and the lead).

    ``t`` (W,) are the frames so far and, after them, the frames up to the one predicted (its
    time last); ``posterior`` (W, M) their posteriors (NaN for those not yet seen); ``model``
    (W, M) each frame's prediction by the model made at its source frame (the horizon rule, NaN
    where none), the predicted frame's last; ``period`` the cardiac period known at the source
    frame (None: not known yet, then it is from the motion, :func:`provisional_period`, which the
    caller gives, or the posterior held). Returns the predicted frame's (M,)."""
    j = lead_source_frames(t, lead)
    k = t.size - 1
    out = model.copy()
    if j[k] < 0 or t[k] - t[j[k]] < 1.5 * dt or not np.isfinite(model[k]).any():
        return out[k]
    d = model - posterior
    ok = np.isfinite(d)
    sq_filter, n_filter = np.where(ok, d * d, 0.0).sum(axis=1), ok.sum(axis=1).astype(np.float64)
    starts = np.sort(np.asarray([r for r in reinit_times if r is not None], dtype=np.float64))
    regimes = np.sort(np.asarray([r for r in (*reinit_times, *restart_times) if r is not None], dtype=np.float64))
    known = np.array([np.nan if period is None else float(period)])
    _combine(t, j, np.array([k], np.int64), known, float(guess_period), float(lead), float(dt), starts, regimes,
             posterior, model, sq_filter, n_filter, out, MIN_SCORED_PERIODS, SHORT_LEAD_PERIODS)
    return out[k]


def _back_frame(i: int, ji: int, T: float, t: np.ndarray, seg_last: float):
    """The frame whose posterior is the fallback prediction of frame ``i`` made at ``ji`` with
    the period ``T`` (NaN: none known): the nearest frame whole periods before, or the posterior
    held (``ji``); and whether it is the motion a period before (after ``seg_last``, the last
    re-initialisation)."""
    if np.isnan(T):
        return ji, False
    tp = t[i] - np.ceil((t[i] - t[ji]) / T - 1e-9) * T
    idx = min(max(int(np.searchsorted(t, tp)), 1), t.size - 1)
    near = idx - 1 if abs(t[idx - 1] - tp) <= abs(t[idx] - tp) else idx
    ok = tp >= t[0] - 1e-9 and tp > seg_last
    return (min(near, ji) if ok else ji), ok


def _combine(t, j, bad, known_period, guess_period, lead, dt, starts, regimes, posterior, ahead_h, sq_filter,
             n_filter, out_h, min_scored, short_lead):
    """:func:`safe_ahead`'s rule at each unlocked frame ``bad[q]`` of one horizon, in place on
    ``out_h`` (the period known at each one's source frame in ``known_period``, NaN for none)."""
    F, M = posterior.shape
    ks = np.empty(F, np.int64)
    backs = np.empty(F, np.int64)
    # each scored frame's squared differences from its frame a period before, summed over the
    # markers: kept for the frame it was last taken from (the period known moves little from one
    # frame to the next, so most frames' sums are reused, not summed again over the markers)
    cached_b = np.full(F, -1, np.int64)
    cached_s = np.zeros(F)
    cached_n = np.zeros(F)
    for q in range(bad.size):
        k = bad[q]
        jk = j[k]
        T = known_period[q]
        period = guess_period if np.isnan(T) else T
        ns = np.searchsorted(starts, t[jk])                  # the re-initialisations before t[jk]
        seg_last = starts[ns - 1] if ns > 0 else -np.inf
        src = _back_frame(k, jk, T, t, seg_last)[0]
        # the predicted frames scored at jk: the last period of them, predicted in this regime
        i0 = int(np.searchsorted(t, t[jk] - period + 1e-9))
        nr = np.searchsorted(regimes, t[jk], side="right")
        if nr > 0:
            i0 = max(i0, int(np.searchsorted(t, regimes[nr - 1] + lead - 1e-9)))
        count = 0
        for i in range(i0, jk + 1):
            if j[i] < 0:
                continue
            b, periodic = _back_frame(i, j[i], T, t, seg_last)
            if src != jk and not periodic:     # the fallback here is a period before: scored where it was one
                continue
            ks[count] = i
            backs[count] = b
            count += 1
        if count + 1 < max(5.0, min_scored * period / dt):           # (+ 1: a period's frames, rounded)
            # too little past to score the two: the motion a period before, or else the rule
            if src != jk or (t[k] - t[jk]) >= short_lead * period:
                for m in range(M):
                    out_h[k, m] = posterior[src, m]
            continue
        sf = nf = 0.0                                                 # the filter's own predictions there
        for c in range(count):
            sf += sq_filter[ks[c]]
            nf += n_filter[ks[c]]
        ef = sf / nf if nf > 0 else np.nan
        sb = nb = 0.0                                  # the fallback, at the period known at jk
        for c in range(count):
            i, b = ks[c], backs[c]
            if i - b <= 0 or i - b >= F:
                continue
            if cached_b[i] != b:
                si = ni = 0.0
                for m in range(M):
                    dm = posterior[i, m] - posterior[b, m]
                    if np.isfinite(dm):
                        si += dm * dm
                        ni += 1.0
                cached_b[i], cached_s[i], cached_n[i] = b, si, ni
            sb += cached_s[i]
            nb += cached_n[i]
        eb = sb / nb if nb > 0 else np.nan
        if not (np.isfinite(ef) and np.isfinite(eb)) or ef + eb <= 0:
            continue
        w = eb / (ef + eb)                                          # the filter's weight
        for m in range(M):
            pred = w * ahead_h[k, m] + (1.0 - w) * posterior[src, m]
            out_h[k, m] = pred if np.isfinite(pred) else posterior[src, m]


if HAVE_NUMBA:                   # one loop, compiled where numba is (about 100x the interpreter's speed)
    _back_frame = njit(cache=True)(_back_frame)
    _combine = njit(cache=True)(_combine)
