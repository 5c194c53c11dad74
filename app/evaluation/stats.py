"""Error statistics of an evaluation, and the truth put beside markers.

- :class:`ErrorStats` (:func:`error_stats`): mean, max and RMS of absolute errors;
- :class:`Coverage` (:func:`coverage`): how often errors fall within one and two sigma;
- :func:`marker_truth`: the truth at markers' membrane coordinates.

    stats = error_stats(prior_mm, truth_mm, held_out, scored_rows)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vision.accuracy import match_markers_to_truth

__all__ = ["Coverage", "ErrorStats", "coverage", "interval_coverage", "error_stats", "marker_truth"]


@dataclass(frozen=True)
class ErrorStats:
    """Mean, maximum and RMS of absolute errors (mm), over ``n`` values (None when n = 0)."""

    mean: float | None
    max: float | None
    rms: float | None
    n: int

    def to_dict(self) -> dict:
        return {"mean": self.mean, "max": self.max, "rms": self.rms, "n": self.n}


def error_stats(pred: np.ndarray, ref: np.ndarray, columns: np.ndarray, rows: np.ndarray) -> ErrorStats:
    """Mean, max and RMS of ``|pred - ref|`` over the selected frames and markers (NaN-aware).

    Parameters
    ----------
    pred, ref : ndarray of shape (F, n_markers)
    columns : ndarray of bool, shape (n_markers,)
    rows : ndarray of bool, shape (F,)
    """
    columns, rows = np.asarray(columns, bool), np.asarray(rows, bool)
    if not columns.any():
        return ErrorStats(None, None, None, 0)
    e = np.abs(pred[rows][:, columns] - ref[rows][:, columns])
    e = e[np.isfinite(e)]
    if e.size == 0:
        return ErrorStats(None, None, None, 0)
    return ErrorStats(float(e.mean()), float(e.max()), float(np.sqrt((e**2).mean())), int(e.size))


@dataclass(frozen=True)
class Coverage:
    """How often errors fall within one and two predicted standard deviations (a calibrated
    Gaussian: 68.3 % and 95.4 %), over ``n`` values (None when n = 0)."""

    within_1sigma: float | None
    within_2sigma: float | None
    n: int

    def to_dict(self) -> dict:
        return {"within_1sigma": self.within_1sigma, "within_2sigma": self.within_2sigma, "n": self.n}


def coverage(pred: np.ndarray, std: np.ndarray, ref: np.ndarray, columns: np.ndarray, rows: np.ndarray, *,
             extra_variance: float = 0.0) -> Coverage:
    """The coverage of ``pred +- std`` over the chosen rows (frames) and columns (markers);
    ``extra_variance`` is added to ``std**2`` (the measurement noise, when the reference is
    the measured deflection rather than the truth)."""
    e = (pred - ref)[np.ix_(rows, columns)]
    s = np.sqrt(std[np.ix_(rows, columns)] ** 2 + extra_variance)
    ok = np.isfinite(e) & np.isfinite(s) & (s > 0)
    if not ok.any():
        return Coverage(None, None, 0)
    z = np.abs(e[ok]) / s[ok]
    return Coverage(float(np.mean(z <= 1.0)), float(np.mean(z <= 2.0)), int(ok.sum()))


def interval_coverage(pred: np.ndarray, q68: np.ndarray, q95: np.ndarray, ref: np.ndarray, columns: np.ndarray,
                      rows: np.ndarray) -> Coverage:
    """The coverage of the calibrated intervals ``pred +- q68`` and ``pred +- q95`` (the spec's
    half-widths; for 3-D positions (..., 3), balls of those radii) over the chosen rows and columns,
    where both exist: in the fields of :class:`Coverage` (``within_1sigma``: within ``q68``,
    ``within_2sigma``: within ``q95``)."""
    d = np.asarray(pred, float) - np.asarray(ref, float)
    e = np.linalg.norm(d, axis=-1) if d.ndim == 3 else np.abs(d)
    e = e[np.ix_(rows, columns)]
    a, b = q68[np.ix_(rows, columns)], q95[np.ix_(rows, columns)]
    ok = np.isfinite(e) & np.isfinite(a) & np.isfinite(b)
    if not ok.any():
        return Coverage(None, None, 0)
    return Coverage(float(np.mean(e[ok] <= a[ok])), float(np.mean(e[ok] <= b[ok])), int(ok.sum()))


def marker_truth(frame, xy: np.ndarray, truth, *, tol_mm: float = 3.0, points_of_interest=None):
    """The truth at markers at membrane coordinates ``xy`` (n, 2) of ``frame``: each marker's truth
    index (-1 where none lies within ``tol_mm``), true positions (F, n, 3) and true deflections
    along ``frame``'s normal (F, n), NaN for the unmatched. The one place a truth is put beside
    markers (the evaluation's deflections and 3-D positions, the app's session).

    ``points_of_interest`` (n,) bool: which markers are points of interest. Where the truth's points
    are those points (a markerless recording: each matches its own truth point), only they are
    matched, not the texture points tracked near them; else they are not matched (a marker
    recording's truth is of its markers)."""
    ids = match_markers_to_truth(frame, xy, truth, tol_mm=tol_mm)
    if points_of_interest is not None and np.asarray(points_of_interest, bool).any():
        poi = np.asarray(points_of_interest, bool)
        theirs = ids[poi]
        truth_is_poi = (theirs.size == truth.marker_xy_mm.shape[0] and (theirs >= 0).all()
                        and np.unique(theirs).size == theirs.size)
        ids = np.where(poi == truth_is_poi, ids, -1)
    ok = ids >= 0
    pos = np.full((truth.position_mm.shape[0], ids.size, 3), np.nan)
    pos[:, ok] = truth.position_mm[:, ids[ok]]
    u = np.full(pos.shape[:2], np.nan)
    u[:, ok] = frame.to_membrane(pos[:, ok])[1]
    return ids, pos, u
