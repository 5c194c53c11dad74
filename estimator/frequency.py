"""Excitation frequencies from measured deflections.

:func:`dominant_omega` is the spectral peak of the mean measured deflection: what
``--omega-hz auto`` and the per-point Fourier baseline use when no frequency is given.
"""

from __future__ import annotations

import numpy as np

__all__ = ["dominant_omega"]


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
    with np.errstate(invalid="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN frames
            x = np.nanmean(measured, axis=1)
    if not np.isfinite(x).any():
        raise ValueError("no measurement in any frame: no frequency can be estimated")
    x = np.where(np.isfinite(x), x, np.nanmean(x)) - np.nanmean(x)
    dt = float(np.median(np.diff(t)))
    n = 8 * x.size
    f = np.fft.rfftfreq(n, dt)
    spec = np.abs(np.fft.rfft(x, n))
    spec[f < min_hz] = 0
    return 2 * np.pi * float(f[np.argmax(spec)])
