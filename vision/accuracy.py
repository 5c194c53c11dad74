"""Vision results against the ground truth of a synthetic recording (tests and benchmarks)."""

from __future__ import annotations

import numpy as np

from formats import MembraneFrame

__all__ = ["match_markers_to_truth", "tracking_accuracy"]


def match_markers_to_truth(frame: MembraneFrame, marker_xy: np.ndarray, truth, *, tol_mm: float = 3.0) -> np.ndarray:
    """Truth index of each tracked marker (-1 where none within ``tol_mm``), by rest position."""
    ours = frame.to_world(marker_xy, 0.0)
    true_frame = MembraneFrame(truth.membrane_center_mm, truth.membrane_normal, truth.membrane_x_axis, truth.radius_mm)
    theirs = true_frame.to_world(truth.marker_xy_mm, 0.0)
    d = np.linalg.norm(ours[:, None, :] - theirs[None], axis=2)
    j = d.argmin(axis=1)
    j[d.min(axis=1) > tol_mm] = -1
    return j


def tracking_accuracy(frame: MembraneFrame, marker_xy: np.ndarray, position_mm: np.ndarray, truth,
                      *, swap_mm: float = 4.0) -> dict:
    """Detection rate, hidden markers measured, 3-D error and identity swaps.

    Parameters
    ----------
    position_mm : ndarray of shape (F, M, 3)
        Tracked marker positions, NaN where not measured.

    A measurement is an identity swap when it lies closer to another true marker than to its
    own, or farther than ``swap_mm`` from its own.
    """
    ids = match_markers_to_truth(frame, marker_xy, truth)
    F, n_markers, _ = position_mm.shape
    measured = np.all(np.isfinite(position_mm), axis=2)
    visible = truth.visible_left & truth.visible_right                      # (F, M_true)
    ok_id = ids >= 0
    vis_ours = np.zeros((F, n_markers), bool)
    vis_ours[:, ok_id] = visible[:, ids[ok_id]]
    true_pos = np.full((F, n_markers, 3), np.nan)
    true_pos[:, ok_id] = truth.position_mm[:, ids[ok_id]]
    err = np.linalg.norm(position_mm - true_pos, axis=2)
    # distance of each measurement to every true marker, for swaps
    swaps = 0
    for k in range(F):
        m = np.flatnonzero(measured[k] & ok_id)
        if m.size:
            d = np.linalg.norm(position_mm[k, m, None, :] - truth.position_mm[k][None], axis=2)
            swaps += int(((d.argmin(axis=1) != ids[m]) | (d[np.arange(m.size), ids[m]] > swap_mm)).sum())
    n_meas = int((measured & ok_id).sum())
    e = err[measured & ok_id]
    # deflection error (frame-invariant up to the estimated plane)
    return dict(
        markers_tracked=n_markers, markers_true=truth.n_markers, markers_unmatched=int((~ok_id).sum()),
        detection_rate=float((measured & vis_ours).sum() / max(vis_ours.sum(), 1)),
        hidden_measured=int((measured & ~vis_ours & ok_id).sum()),
        hidden_measured_fraction=float((measured & ~vis_ours & ok_id).sum() / max(n_meas, 1)),
        median_error_mm=float(np.median(e)) if e.size else float("nan"),
        p95_error_mm=float(np.percentile(e, 95)) if e.size else float("nan"),
        swaps=swaps, swaps_per_1000=1000.0 * swaps / max(n_meas, 1), marker_frames=n_meas,
        measured_per_frame=float(measured.sum(axis=1).mean()),
    )
