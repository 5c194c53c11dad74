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

The filter itself is not changed: ``s`` does not enter its gain, its gate or its likelihood.
Measured on the vision tracks of the simulator's paper and drift recordings (20 s) and of the
shared development render (4 s), held-out markers one frame ahead: within one sigma 0.971 /
0.716 / 0.853 with the model's sigma, 0.726 / 0.659 / 0.708 scaled (within two sigma 1.000 /
0.929 / 0.975 and 0.957 / 0.905 / 0.926). The window, the quantile and the blocks were chosen on
those three; windows of 0.5-2 s give within one sigma within 0.03 of these. A mean of the
squared normalised innovations instead of the quantile, or a quantile of two sigma, did worse
on them (the tails are heavier at the held-out markers than at the measured ones).
"""

from __future__ import annotations

import numpy as np

__all__ = ["BLOCK_FRAMES", "MIN_VALUES", "ONE_SIGMA", "WINDOW_S", "InnovationScale", "innovation_scale",
           "run_scale"]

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
    lo = np.searchsorted(t, t - window_s, side="left")
    for b in range(0, F, BLOCK_FRAMES):
        v = z[lo[b]:b].ravel()
        scale[b:b + BLOCK_FRAMES] = _factor(v[np.isfinite(v)])
    return scale


def run_scale(run, measured: np.ndarray) -> np.ndarray:
    """:func:`innovation_scale` of a :class:`estimator.FilterRun` over the deflections it was
    given, ``measured`` (F, n_markers): at its measurement markers."""
    meas = list(run.config.measurement)
    return innovation_scale(run.t, np.asarray(measured, float)[:, meas], run.prior_mm[:, meas],
                            run.prior_std_mm[:, meas], run.used[:, meas])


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
