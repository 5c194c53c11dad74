"""The headless pipeline: measurements in, the estimator over every frame, results out.

This is what ``membrane run`` and the app drive; it imports no GUI code, so tests and
benchmarks run it directly.
"""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
from threadpoolctl import threadpool_limits

from estimator import MembraneConfig, MembraneEstimator, choose_measurement_markers, preset
from vision.formats import Results, Tracks
from vision.geometry import DEFAULT_RADIUS_MARGIN, MembraneFrame, fit_frame_to_points

__all__ = ["marker_geometry", "select_measurement", "make_config", "run_estimator", "run_tracks", "ahead_predictions"]


def marker_geometry(tracks: Tracks, *, radius_margin: float = DEFAULT_RADIUS_MARGIN):
    """Membrane frame, marker membrane coordinates and measured deflections of tracks.

    Each marker's ``(x, y)`` is its mean position over the frames where it was seen,
    projected into the rim plane. Without a frame in the file, the plane is fitted through
    the markers' mean positions (:func:`vision.geometry.fit_frame_to_points`).

    Returns
    -------
    frame : MembraneFrame
    xy : ndarray of shape (M, 2)
    measured : ndarray of shape (F, M)
        Deflection, NaN where the marker is missing.
    """
    seen = tracks.available()
    never = np.flatnonzero(~seen.any(axis=0))
    if never.size:
        raise ValueError(f"markers {never.tolist()} have no finite position in any frame of the tracks")
    with np.errstate(invalid="ignore"):
        mean_pos = np.nanmean(np.where(seen[..., None], tracks.position_mm, np.nan), axis=0)
    frame = tracks.frame if tracks.frame is not None else fit_frame_to_points(mean_pos, radius_margin=radius_margin)
    xy, _ = frame.to_membrane(mean_pos)
    _, u = frame.to_membrane(tracks.position_mm)
    return frame, xy, np.where(seen, u, np.nan)


def select_measurement(n_markers: int, *, markers=None, n_measurement: int | None = None, seed: int = 0):
    """Indices of the measurement (collocation) markers: explicit, or ``n_measurement`` at random."""
    if markers is not None:
        idx = tuple(int(i) for i in markers)
        bad = [i for i in idx if not 0 <= i < n_markers]
        if bad:
            raise ValueError(f"measurement markers {bad} do not exist (markers are 0..{n_markers - 1})")
        return idx
    if n_measurement is None:
        return tuple(range(n_markers))
    if n_measurement > n_markers:
        raise ValueError(f"--n-measurement {n_measurement} is more than the {n_markers} markers in the data")
    return choose_measurement_markers(n_markers, n_measurement, seed)


def make_config(xy: np.ndarray, frame: MembraneFrame, measurement, *, preset_name: str = "paper", **params) -> MembraneConfig:
    """An estimator config for markers at membrane coordinates ``xy`` (M, 2)."""
    r = np.hypot(xy[:, 0], xy[:, 1])
    outside = np.flatnonzero(r >= frame.radius_mm)
    if outside.size:
        raise ValueError(
            f"markers {outside.tolist()} lie at r = {r[outside].round(2).tolist()} mm, outside the membrane "
            f"radius {frame.radius_mm:.2f} mm"
        )
    params = {k: v for k, v in params.items() if v is not None}
    return preset(preset_name, marker_r_mm=r, marker_phi=np.arctan2(xy[:, 1], xy[:, 0]),
                  measurement=tuple(measurement), radius_mm=frame.radius_mm, **params)


def ahead_predictions(est: MembraneEstimator, t: np.ndarray, states: np.ndarray, horizons_s) -> np.ndarray:
    """Predictions of frame k from the data up to ``t_k - h`` for each horizon ``h``.

    The prediction starts from the posterior state of the last frame ``j`` with
    ``t_j <= t_k - h`` (so the actual lead ``t_k - t_j`` is at least ``h``) and uses the
    model and, for ``setpoint``, the excitation fitted at ``j``. NaN where no such frame.

    Returns
    -------
    ndarray of shape (H, F, n_markers)
    """
    horizons = np.asarray(horizons_s, dtype=np.float64)
    out = np.full((horizons.size, t.size, est.config.n_markers), np.nan)
    n_ef = est.n_ef
    for h, lead in enumerate(horizons):
        j = np.searchsorted(t, t - lead + 1e-9, side="right") - 1
        ok = np.flatnonzero(j >= 0)
        if not ok.size:
            continue
        dt = t[ok] - t[j[ok]]
        keys = np.round(dt * 1e12).astype(np.int64)
        for key in np.unique(keys):
            sel = ok[keys == key]
            Phi_a = est.dynamics.transition(key * 1e-12)[:n_ef]
            out[h, sel] = (states[j[sel]] @ Phi_a.T) @ est.H_markers.T
    return out


def run_estimator(config: MembraneConfig, t: np.ndarray, measured: np.ndarray, *, horizons_s=(0.05, 0.1, 0.2)):
    """Run the filter over all frames.

    Parameters
    ----------
    config : MembraneConfig
    t : ndarray of shape (F,)
    measured : ndarray of shape (F, n_markers)
        Measured deflection of every marker, NaN where missing; only the measurement
        markers are fed to the filter.

    Returns
    -------
    dict of arrays: ``prior_mm``, ``prior_std_mm``, ``posterior_mm``, ``posterior_std_mm``,
    ``ahead_mm``, ``used``, ``rejected``, ``log_likelihood``, ``states``.
    """
    est = MembraneEstimator(config)
    F, M = measured.shape
    meas = list(config.measurement)
    prior, prior_std = np.empty((F, M)), np.empty((F, M))
    post, post_std = np.empty((F, M)), np.empty((F, M))
    used, rejected = np.zeros((F, M), bool), np.zeros((F, M), bool)
    ll = np.empty(F)
    states = np.empty((F, est.x.size))
    with threadpool_limits(1, user_api="blas"):
        for k in range(F):
            prior[k], prior_std[k] = est.estimate(t[k], return_std=True)
            report = est.update(measured[k, meas], None, t[k])
            post[k], post_std[k] = est.deflection_at(est.H_markers)
            used[k, meas], rejected[k, meas] = report.used, report.rejected
            ll[k] = report.log_likelihood
            states[k] = est.x
        ahead = ahead_predictions(est, t, states, horizons_s)
    return dict(prior_mm=prior, prior_std_mm=prior_std, posterior_mm=post, posterior_std_mm=post_std,
                ahead_mm=ahead, used=used, rejected=rejected, log_likelihood=ll, states=states, estimator=est)


def run_tracks(tracks: Tracks, *, measurement_markers=None, n_measurement: int | None = None, seed: int = 0,
               horizons_s=(0.05, 0.1, 0.2), radius_margin: float = DEFAULT_RADIUS_MARGIN,
               preset_name: str = "paper", **params) -> Results:
    """``membrane run`` on tracks: frame, measurement selection, filter, results."""
    frame, xy, measured = marker_geometry(tracks, radius_margin=radius_margin)
    meas = select_measurement(tracks.n_markers, markers=measurement_markers, n_measurement=n_measurement, seed=seed)
    config = make_config(xy, frame, meas, preset_name=preset_name, **params)
    out = run_estimator(config, tracks.t, measured, horizons_s=horizons_s)
    is_meas = np.zeros(tracks.n_markers, bool)
    is_meas[list(meas)] = True
    cfg_json = json.dumps({k: v for k, v in asdict(config).items()})
    return Results(
        t=tracks.t, frame=frame, marker_xy_mm=xy, marker_rest_mm=frame.to_world(xy), is_measurement=is_meas,
        measured_mm=measured, prior_mm=out["prior_mm"], posterior_mm=out["posterior_mm"],
        prior_std_mm=out["prior_std_mm"], horizons_s=np.asarray(horizons_s, dtype=np.float64), ahead_mm=out["ahead_mm"],
        extra=dict(posterior_std_mm=out["posterior_std_mm"], used=out["used"], rejected=out["rejected"],
                   log_likelihood=out["log_likelihood"], config_json=np.array(cfg_json)),
    )
