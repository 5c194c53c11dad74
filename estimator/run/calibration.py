"""The reported predictive standard deviation, scaled by the run's own recent innovations
(:func:`innovation_scale`).

The filter's prior standard deviation ``sigma`` at a point follows from the model's noise
(``sigma_w``, ``sigma_v``, ...) and the pattern of measured markers, not from the data: on this
project's recordings it is the same to 1 % on a still and on a drifting heart, whose one-frame
errors differ 2.5-fold. So a results file reports ``s_k sigma``, with ``s_k`` the 68.3 % quantile
(the fraction a Gaussian has within one sigma) of ``|z - prior| / sigma`` over the measurements
the filter used in the second before frame ``k``: each marker's one-frame-ahead error in units
of its own sigma, the marker's measured value standing in for the truth. It is causal (frame k's
own measurements are not used) and it is taken from a quantile, not a mean, because the errors
are heavy-tailed.

Frame by frame (the per-frame API: :meth:`estimator.MembraneEstimator.step`), the same factor
comes from :class:`InnovationScale`, fed each frame's measurements, prior and the update's
``used`` after the update.

The filter itself is not changed: ``s`` does not enter its gain, its gate or its likelihood. The
window, the quantile and the blocks were chosen on the simulator's paper and drift recordings and
the shared development render. The measured values stand in for the truth and carry the vision's
error, which is autocorrelated and partly absorbed by the prior, so the scaled sigma over-covers
where the prediction is good (the coverage measured, and the remedies tried, are in the changelog
and in issue 42).

A prediction ahead (the results' ``ahead_mm``, including the fallback of predictions made while
not locked) has its own sigma, :func:`ahead_std`: the reported prior sigma at the frame after the
one it was made from, widened by a lead's error common to every marker, ``sqrt(a^2 + c^2)``. The
``c^2`` is taken as the scale is, from the same window, blocks and quantile: the ``ONE_SIGMA``
quantile of ``e^2 - a^2`` over the measurements whose frames were predicted from data before the
block (``e``: their error at that lead), which makes ``ONE_SIGMA`` of those errors fall within
``sqrt(a^2 + c^2)`` (``e <= sqrt(a^2 + c^2)`` is ``e^2 - a^2 <= c^2``). So it covers the fallback
where the fallback is what was predicted, and grows with the lead as the run's own errors do.
After a restart of the excitation (an acquisition) or a re-initialisation only the predictions
made since count; until there are enough of them, the largest ``c^2`` of the run so far.
"""

from __future__ import annotations

import math

import numpy as np

from estimator.filter.kernel import HAVE_NUMBA
from estimator.run.horizon import lead_source_frames

if HAVE_NUMBA:
    from numba import njit

__all__ = ["BLOCK_FRAMES", "MIN_VALUES", "ONE_SIGMA", "WINDOW_S", "InnovationScale", "ahead_std",
           "innovation_scale", "run_ahead_std", "run_scale"]

#: The past whose innovations set a frame's scale, s: about a heartbeat.
WINDOW_S = 1.0
#: The fraction of a Gaussian within one standard deviation.
ONE_SIGMA = 0.6826894921370859
#: Fewer normalised innovations than this in the window: no scale (1, the model's sigma).
MIN_VALUES = 20
#: The scale is taken afresh every this many frames (from the window before the first of them).
BLOCK_FRAMES = 8


def innovation_scale(t: np.ndarray, measured: np.ndarray, prior: np.ndarray, prior_std: np.ndarray,
                     used: np.ndarray, window_s: float = WINDOW_S) -> np.ndarray:
    """(F,) the factor of each frame's reported prior standard deviation.

    ``measured``, ``prior``, ``prior_std`` and ``used`` are (F, n) over the same points (the
    measurement markers): the values the filter was given, its prior mean and standard
    deviation there, and which values its update used. For frames ``b .. b + BLOCK_FRAMES - 1``
    the factor is the ``ONE_SIGMA`` quantile of ``|measured - prior| / prior_std`` over the used
    values of the frames in ``[t_b - window_s, t_b)``; 1 where fewer than ``MIN_VALUES`` are
    there.
    """
    t = np.asarray(t, dtype=np.float64)
    F = t.size
    scale = np.ones(F)
    z = np.where(_usable(used, prior_std), _normalised(measured, prior, prior_std), np.nan)
    b = np.arange(0, F, BLOCK_FRAMES)
    q = block_quantiles(z, np.searchsorted(t, t[b] - window_s, side="left"), b, ONE_SIGMA, MIN_VALUES)
    q = np.where(q > 0, q, 1.0)                          # NaN (too few values) and 0: the model's sigma
    scale[:] = np.repeat(q, BLOCK_FRAMES)[:F]
    return scale


def run_scale(run, measured: np.ndarray) -> np.ndarray:
    """:func:`innovation_scale` of a :class:`estimator.FilterRun` over the deflections it was
    given, ``measured`` (F, n_markers): at its measurement markers."""
    meas = list(run.config.measurement)
    return innovation_scale(run.t, np.asarray(measured, float)[:, meas], run.prior_mm[:, meas],
                            run.prior_std_mm[:, meas], run.used[:, meas])


def ahead_std(t: np.ndarray, horizons_s, measured: np.ndarray, ahead: np.ndarray, prior_std: np.ndarray,
              used: np.ndarray, scored: np.ndarray, regime_starts=(), window_s: float = WINDOW_S) -> np.ndarray:
    """(H, F, n) the standard deviation of each prediction ahead, ``ahead`` (H, F, n) at the leads
    ``horizons_s`` (module docstring).

    ``measured``, ``prior_std`` (the reported prior sigma) and ``used`` are (F, n) over every
    marker; ``scored`` (n,) marks the markers whose measured values count (the measurement
    markers). The prediction of frame k, made at frame ``j`` (the horizon rule,
    :func:`estimator.run.horizon.lead_source_frames`), has ``sqrt(a^2 + c_j^2)`` with ``a`` the prior
    sigma of frame ``j + 1`` (made from data up to ``j``; of frame k for a lead under a frame) and
    ``c_j^2`` from that lead's predictions of the frames in ``[t_b - window_s, t_b]``, ``b`` the
    first frame of ``j``'s block, all of them known at ``j``.

    Only predictions of the same regime count: made at or after the last of ``regime_starts``
    (the run's restarts and re-initialisations, :func:`estimator.run.horizon.regime_starts`) before
    ``t_b``. Where the window holds fewer than ``MIN_VALUES`` of them, every one since that start
    counts; with fewer still (just after a start), the largest ``c^2`` the run has had so far (the
    worst it has been, not the old regime's latest), and NaN before it has had any.
    """
    leads = np.asarray(horizons_s, dtype=np.float64).reshape(-1)
    starts = np.sort(np.asarray(regime_starts, dtype=np.float64).reshape(-1))
    return np.stack([_lead_std(np.asarray(t, dtype=np.float64), float(lead), measured, ahead[h], prior_std, used,
                               scored, starts, window_s) for h, lead in enumerate(leads)]).reshape(np.shape(ahead))


def _lead_std(t, lead_s, measured, ahead, prior_std, used, scored, starts, window_s) -> np.ndarray:
    """:func:`ahead_std` at one lead: (F, n)."""
    F = t.size
    j = lead_source_frames(t, lead_s)
    src = np.minimum(np.maximum(j + 1, 0), np.arange(F))      # a lead under a frame (0): frame k's own prior
    with np.errstate(invalid="ignore"):
        a = np.where(j[:, None] >= 0, np.asarray(prior_std, float)[src], np.nan)
        d = (np.asarray(measured, float) - np.asarray(ahead, float)) ** 2 - a * a
    ok = np.asarray(used, bool) & np.asarray(scored, bool)[None, :] & np.isfinite(d)
    d = np.where(ok, d, np.nan)
    made = np.where(j >= 0, t[np.maximum(j, 0)], -np.inf)   # when each frame's prediction was made (non-decreasing)
    b = np.arange(0, F, BLOCK_FRAMES)
    ns = np.searchsorted(starts, t[b], side="right")
    first = np.zeros(b.size, np.int64)                 # each block's regime's first frame
    if starts.size:
        first = np.where(ns > 0, np.searchsorted(made, starts[np.maximum(ns - 1, 0)], side="left"), 0)
    lo = np.maximum(np.searchsorted(t, t[b] - window_s, side="left"), first)
    q = block_quantiles(d, lo, b + 1, ONE_SIGMA, MIN_VALUES)
    few = np.flatnonzero(np.isnan(q))                    # too few in the window: all of the regime's so far
    if few.size:
        q[few] = block_quantiles(d, first[few], b[few] + 1, ONE_SIGMA, MIN_VALUES)
    q = np.maximum(q, 0.0)                               # (NaN stays NaN)
    worst = np.fmax.accumulate(q)                        # the largest so far (NaN before any)
    c2 = np.repeat(np.where(np.isnan(q), worst, q), BLOCK_FRAMES)[:F]
    ck = np.where(j >= 0, c2[np.maximum(j, 0)], np.nan)
    return np.sqrt(a * a + ck[:, None])


def run_ahead_std(run, measured: np.ndarray, prior_std: np.ndarray) -> np.ndarray:
    """(H, F, n_markers) :func:`ahead_std` of a :class:`estimator.FilterRun`'s predictions ahead,
    from the deflections it was given and its reported (scaled) prior sigma."""
    scored = np.zeros(run.prior_mm.shape[1], bool)
    scored[list(run.config.measurement)] = True
    return ahead_std(run.t, run.horizons_s, measured, run.ahead_mm, prior_std, run.used, scored,
                     regime_starts=run.regime_starts)


def block_quantiles(values: np.ndarray, start: np.ndarray, stop: np.ndarray, q: float,
                    min_values: int) -> np.ndarray:
    """(B,) the ``q`` quantile (numpy's default, linear) of the finite entries of the rows
    ``values[start[i]:stop[i]]`` of ``values`` (F, n), for each block ``i``; NaN where fewer
    than ``min_values`` are finite. Compiled when numba is there (equal to ``np.quantile``)."""
    values = np.ascontiguousarray(values, dtype=np.float64)
    values = values.reshape(values.shape[0], -1)
    start = np.ascontiguousarray(start, dtype=np.int64).reshape(-1)
    stop = np.ascontiguousarray(stop, dtype=np.int64).reshape(-1)
    if start.shape != stop.shape:
        raise ValueError(f"start {start.shape} and stop {stop.shape} must have the same shape")
    if HAVE_NUMBA:
        return _block_quantiles_compiled(values, start, stop, float(q), int(min_values))
    out = np.full(start.size, np.nan)
    for i, (a, b) in enumerate(zip(start, stop)):
        v = values[max(a, 0):max(b, 0)].ravel()
        v = v[np.isfinite(v)]
        if v.size >= max(min_values, 1):
            out[i] = np.quantile(v, q)
    return out


def _quantile(v, q):  # pragma: no cover - compiled
    """``np.quantile(v, q)`` (method "linear") of the finite ``v``, as numpy computes it, from one
    partition (the two order statistics it needs: the k-th and the least above it)."""
    n = v.shape[0]
    vi = (n - 1) * q
    if vi >= n - 1:
        return v.max()
    if vi < 0:
        return v.min()
    k = math.floor(vi)
    g = vi - k
    part = np.partition(v, k)
    a, b = part[k], part[k + 1:].min()
    diff = b - a
    return b - diff * (1 - g) if g >= 0.5 else a + diff * g


def _block_quantiles_py(values, start, stop, q, min_values):  # pragma: no cover - compiled
    F, n = values.shape
    out = np.full(start.shape[0], np.nan)
    finite = np.empty(F * n)              # the finite values, row after row: a block's are one slice
    row = np.zeros(F + 1, np.int64)
    m = 0
    for r in range(F):
        for c in range(n):
            v = values[r, c]
            if math.isfinite(v):
                finite[m] = v
                m += 1
        row[r + 1] = m
    for i in range(start.shape[0]):
        a, b = row[min(max(start[i], 0), F)], row[min(max(stop[i], 0), F)]
        if b - a >= max(min_values, 1):
            out[i] = _quantile(finite[a:b], q)
    return out


if HAVE_NUMBA:
    _quantile = njit(cache=True)(_quantile)
    _block_quantiles_compiled = njit(cache=True)(_block_quantiles_py)


def _normalised(measured, prior, prior_std) -> np.ndarray:
    """``|measured - prior| / prior_std`` (NaN or inf where it is not defined)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.abs(np.asarray(measured, float) - np.asarray(prior, float)) / np.asarray(prior_std, float)


def _usable(used, prior_std) -> np.ndarray:
    """The values that count: used by the update, with a positive standard deviation."""
    with np.errstate(invalid="ignore"):
        return np.asarray(used, bool) & (np.asarray(prior_std, float) > 0)


def _factor(values: np.ndarray) -> float:
    """The ``ONE_SIGMA`` quantile of finite normalised innovations; 1 with fewer than ``MIN_VALUES``."""
    if values.size < MIN_VALUES:
        return 1.0
    q = float(np.quantile(values, ONE_SIGMA))
    return q if q > 0 else 1.0

class InnovationScale:
    """:func:`innovation_scale` frame by frame, for the per-frame API. For each frame ``t``:
    report the prior standard deviation times :meth:`scale_for` ``(t)``, then, after the update,
    :meth:`add` the frame's measurements, prior mean and standard deviation at the measurement
    markers and the update's ``used``. The factors are the whole run's :func:`innovation_scale`.
    """

    def __init__(self, window_s: float = WINDOW_S):
        if not (np.isfinite(window_s) and window_s > 0):
            raise ValueError(f"window_s = {window_s!r} must be a positive number of seconds")
        self.window_s = float(window_s)
        self._t: list[float] = []
        self._z: list[np.ndarray] = []
        self._n = 0                          # frames added
        self._scale = 1.0

    def scale_for(self, t: float) -> float:
        """The factor of frame ``t``'s prior standard deviation, ``t`` the frame after those added
        (a block's first frame takes it afresh from the window before it; 1 until ``MIN_VALUES``
        normalised innovations are there)."""
        if self._n % BLOCK_FRAMES == 0:
            v = [z for ti, z in zip(self._t, self._z) if ti >= float(t) - self.window_s]
            self._scale = _factor(np.concatenate(v) if v else np.empty(0))
        return self._scale

    def add(self, t: float, measured, prior, prior_std, used) -> None:
        """Frame ``t``'s values at the measurement markers, after its update."""
        t = float(t)
        if not np.isfinite(t) or (self._t and t < self._t[-1]):
            raise ValueError(f"t = {t!r}: times must be finite and not go backwards")
        z = _normalised(measured, prior, prior_std)
        self._t.append(t)
        self._z.append(z[_usable(used, prior_std) & np.isfinite(z)])
        self._n += 1
        while self._t[0] < t - self.window_s:         # before every window still to come
            self._t.pop(0)
            self._z.pop(0)
