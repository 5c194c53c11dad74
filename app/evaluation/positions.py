"""3-D errors of a run (the spec's "3-D positions"), beside the deflections' errors.

Where a results file holds ``position_prior_mm`` / ``position_ahead_mm``, :func:`position_scores`
scores the Euclidean distance of each prediction to the reference positions (the truth's
marker positions where a truth file is given, else the measured 3-D positions of the tracks
the run was made from), at the held-out and the measurement markers, over the scored frames
and over those of them where the estimator was ``locked``.
"""

from __future__ import annotations

import numpy as np

from formats import Results

from .stats import ErrorStats, marker_truth

__all__ = ["reference_positions", "position_scores", "distance_stats"]


def distance_stats(pred: np.ndarray, ref: np.ndarray, columns: np.ndarray, rows: np.ndarray) -> ErrorStats:
    """Mean, max and RMS of the 3-D distance ``|pred - ref|`` (pred, ref: (F, M, 3)) over the
    chosen frames and markers (NaN-aware)."""
    columns, rows = np.asarray(columns, bool), np.asarray(rows, bool)
    if not columns.any() or not rows.any():
        return ErrorStats(None, None, None, 0)
    d = np.linalg.norm(pred[rows][:, columns] - ref[rows][:, columns], axis=-1)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return ErrorStats(None, None, None, 0)
    return ErrorStats(float(d.mean()), float(d.max()), float(np.sqrt((d ** 2).mean())), int(d.size))


def reference_positions(results: Results, truth=None, tracks_position_mm=None, *, tol_mm: float = 3.0):
    """(F, M, 3) positions to score 3-D predictions against, and their name, or (None, None)."""
    if truth is not None:
        return marker_truth(results.frame, results.marker_xy_mm, truth, tol_mm=tol_mm,
                            points_of_interest=results.extra.get("is_point_of_interest"))[1], "truth"
    if tracks_position_mm is not None:
        ref = np.asarray(tracks_position_mm, dtype=np.float64)
        if ref.shape != (results.n_frames, results.n_markers, 3):
            raise ValueError(f"the tracks' positions {ref.shape} do not match the results' frames and markers")
        return ref, "measured"
    return None, None


def position_scores(results: Results, ref: np.ndarray, rows: np.ndarray) -> dict:
    """3-D errors of the prior (one frame ahead) and of each ``position_ahead_mm`` horizon, at
    held-out and measurement markers, over ``rows`` and over its locked frames."""
    if results.position_prior_mm is None or ref is None:
        return {}
    held, meas = ~results.is_measurement, results.is_measurement
    locked = rows & (results.locked if results.locked is not None else True)
    preds = {"prior": results.position_prior_mm}
    if results.position_ahead_mm is not None:
        for h, p in zip(results.horizons_s, results.position_ahead_mm):
            preds[f"ahead {h:.4f} s"] = p
    out = {}
    for name, p in preds.items():
        out[name] = {"held_out": distance_stats(p, ref, held, rows), "measurement": distance_stats(p, ref, meas, rows),
                     "held_out_locked": distance_stats(p, ref, held, locked),
                     "measurement_locked": distance_stats(p, ref, meas, locked)}
    return out
