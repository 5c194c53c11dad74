"""What a tracker expects of each point in the next frame: the estimator's prediction, or its own past."""

from __future__ import annotations

import numpy as np

__all__ = ["prediction_or_coast"]


def prediction_or_coast(t: float, predicted_u, predicted_std, last_u: np.ndarray, last_t: np.ndarray, floor_mm: float,
                        growth_mm_per_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A tracker's prediction per point: the estimator's deflection and standard deviation (0 and inf
    where not finite), or, without an estimator, each point's own last measurement ``last_u`` (at
    ``last_t``) with a standard deviation of ``floor_mm`` growing by ``growth_mm_per_s`` while it is
    not measured (0 and inf where never measured)."""
    if predicted_u is None:
        known = np.isfinite(last_u)
        return (np.where(known, last_u, 0.0),
                np.where(known, floor_mm + growth_mm_per_s * (t - last_t), np.inf))
    u = np.asarray(predicted_u, float)
    std = np.asarray(predicted_std, float)
    bad = ~np.isfinite(u) | ~np.isfinite(std)
    return np.where(bad, 0.0, u), np.where(bad, np.inf, std)
