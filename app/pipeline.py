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

__all__ = ["marker_geometry", "select_measurement", "make_config", "run_estimator", "run_tracks", "ahead_predictions",
           "recording_calibration", "track_only", "run_recording", "RecordingRun"]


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


class _FilterLog:
    """Per-frame outputs of an estimator run, recorded the same way by every run loop."""

    def __init__(self, est: MembraneEstimator, F: int, M: int, keep_covariance: bool = False):
        self.prior, self.prior_std = np.empty((F, M)), np.empty((F, M))
        self.post, self.post_std = np.empty((F, M)), np.empty((F, M))
        self.used, self.rejected = np.zeros((F, M), bool), np.zeros((F, M), bool)
        self.ll = np.empty(F)
        self.states = np.empty((F, est.x.size))
        self.cov = np.empty((F, est.n_ef, est.n_ef)) if keep_covariance else None
        self.meas = list(est.config.measurement)

    def predict(self, k: int, est: MembraneEstimator, t: float):
        self.prior[k], self.prior_std[k] = est.estimate(t, return_std=True)
        return self.prior[k], self.prior_std[k]

    def update(self, k: int, est: MembraneEstimator, u_markers: np.ndarray, t: float) -> None:
        report = est.update(u_markers[self.meas], None, t)
        self.post[k], self.post_std[k] = est.deflection_at(est.H_markers)
        self.used[k, self.meas], self.rejected[k, self.meas] = report.used, report.rejected
        self.ll[k] = report.log_likelihood
        self.states[k] = est.x
        if self.cov is not None:
            self.cov[k] = est.P[: est.n_ef, : est.n_ef]

    def arrays(self, est: MembraneEstimator, t: np.ndarray, horizons_s) -> dict:
        out = dict(prior_mm=self.prior, prior_std_mm=self.prior_std, posterior_mm=self.post,
                   posterior_std_mm=self.post_std, ahead_mm=ahead_predictions(est, t, self.states, horizons_s),
                   used=self.used, rejected=self.rejected, log_likelihood=self.ll, states=self.states, estimator=est)
        if self.cov is not None:
            out["alpha_cov"] = self.cov
        return out


def run_estimator(config: MembraneConfig, t: np.ndarray, measured: np.ndarray, *, horizons_s=(0.05, 0.1, 0.2),
                  keep_covariance: bool = False, should_stop=None, progress=None):
    """Run the filter over all frames.

    Parameters
    ----------
    config : MembraneConfig
    t : ndarray of shape (F,)
    measured : ndarray of shape (F, n_markers)
        Measured deflection of every marker, NaN where missing; only the measurement
        markers are fed to the filter.

    keep_covariance : bool
        Also return ``alpha_cov`` (F, N_EF, N_EF), the posterior covariance of the modal
        amplitudes per frame (for standard deviations anywhere on the membrane).
    should_stop : callable, optional
        Checked every 64 frames; when it returns True the run stops and None is returned.
    progress : callable(done, total), optional

    Returns
    -------
    dict of arrays: ``prior_mm``, ``prior_std_mm``, ``posterior_mm``, ``posterior_std_mm``,
    ``ahead_mm``, ``used``, ``rejected``, ``log_likelihood``, ``states`` (and ``alpha_cov``).
    """
    est = MembraneEstimator(config)
    F, M = measured.shape
    log = _FilterLog(est, F, M, keep_covariance)
    with threadpool_limits(1, user_api="blas"):
        for k in range(F):
            if should_stop is not None and k % 64 == 0:
                if should_stop():
                    return None
                if progress is not None:
                    progress(k, F)
            log.predict(k, est, t[k])
            log.update(k, est, measured[k], t[k])
        return log.arrays(est, t, horizons_s)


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


# ----------------------------------------------------------------------------- recordings
def recording_calibration(rec, *, log=print):
    """The recording's calibration: ``calibration.yaml``, or computed from ``calibration/``."""
    from vision.calibrate import calibrate_stereo

    if rec.calibration is not None:
        return rec.calibration, None
    if rec.board is None:
        raise ValueError(f"{rec.path}: no calibration file, and recording.json has no 'board' to calibrate from")
    b = rec.board
    cal, report = calibrate_stereo(rec.calibration_pairs(), b["cols"], b["rows"], b["square_mm"], rec.image_size)
    log(f"calibrated from {len(report.pairs_used)} chessboard pairs: RMS {report.rms_left:.3f} / "
        f"{report.rms_right:.3f} / stereo {report.rms_stereo:.3f} px")
    return cal, report


def _tracks_from(frame, markers, t, positions, frames_tracks) -> Tracks:
    extra = dict(
        marker_rest_xy_mm=markers.xy_mm,
        uv_left=np.stack([f.uv_left for f in frames_tracks]),
        uv_right=np.stack([f.uv_right for f in frames_tracks]),
        source=np.stack([f.source for f in frames_tracks]),
    )
    return Tracks(np.asarray(t, float), positions, frame, extra)


def track_only(rec, *, progress=None, log=print) -> Tracks:
    """``membrane track``: vision only (each marker predicted by its own last measurement)."""
    from vision.tracking import initialise, track_recording

    cal, _ = recording_calibration(rec, log=log)
    frame, markers, params = initialise(rec, cal)
    log(f"rim: centre {np.round(frame.center_mm, 2).tolist()} mm, radius {frame.radius_mm:.2f} mm; "
        f"{len(markers)} markers")
    ft = track_recording(rec, cal, frame, markers, params, progress=progress)
    return _tracks_from(frame, markers, rec.t, np.stack([f.position_mm for f in ft]), ft)


class RecordingRun:
    """A recording tracked with the estimator in the loop (Fig. 4 of the paper).

    Attributes
    ----------
    tracks : Tracks
        The measured marker positions (and per-frame image measurements in ``extra``).
    results : Results
    frame_tracks : list of FrameTracks
        Per frame: measured and predicted image positions and search windows.
    """

    def __init__(self, tracks, results, frame_tracks, config, calibration, markers):
        self.tracks, self.results, self.frame_tracks = tracks, results, frame_tracks
        self.config, self.calibration, self.markers = config, calibration, markers


def run_recording(rec, *, measurement_markers=None, n_measurement: int | None = 30, seed: int = 0,
                  horizons_s=(0.05, 0.1, 0.2), preset_name: str = "paper", progress=None, log=print,
                  **params) -> RecordingRun:
    """``membrane run REC``: calibration, rim and markers, model-guided tracking, estimation."""
    import cv2

    from vision.tracking import StereoTracker, initialise

    cal, _ = recording_calibration(rec, log=log)
    frame, markers, tparams = initialise(rec, cal)
    M = len(markers)
    hint = rec.meta.get("excitation_hz")
    if params.get("omega") is None and isinstance(hint, (int, float)) and hint > 0:
        params["omega"] = 2 * np.pi * float(hint)  # the recording's hint, not the preset's rate
        log(f"excitation frequency {hint} Hz from recording.json")
    if n_measurement is not None and measurement_markers is None:
        n_measurement = min(n_measurement, M)
    meas = select_measurement(M, markers=measurement_markers, n_measurement=n_measurement, seed=seed)
    config = make_config(markers.xy_mm, frame, meas, preset_name=preset_name, **params)
    est = MembraneEstimator(config)
    diameter = float((rec.meta.get("membrane") or {}).get("marker_diameter_mm", 5.0))
    tracker = StereoTracker(cal, frame, markers, tparams, marker_diameter_mm=diameter)
    F = rec.n_frames
    t = rec.t
    measured = np.full((F, M), np.nan)
    positions = np.full((F, M, 3), np.nan)
    log = _FilterLog(est, F, M)
    frame_tracks = []
    meas_idx = list(meas)
    cv2_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(1, user_api="blas"):
            for k, (left, right) in enumerate(rec.iter_gray()):
                prior, prior_std = log.predict(k, est, t[k])
                ft = tracker.track(left, right, float(t[k]), prior, prior_std)
                frame_tracks.append(ft)
                positions[k] = ft.position_mm
                ok = ft.measured
                if ok.any():
                    measured[k, ok] = frame.to_membrane(ft.position_mm[ok])[1]
                log.update(k, est, measured[k], t[k])
                if progress is not None:
                    progress(k + 1, F)
            out = log.arrays(est, t, horizons_s)
    finally:
        cv2.setNumThreads(cv2_threads)
    is_meas = np.zeros(M, bool)
    is_meas[meas_idx] = True
    tracks = _tracks_from(frame, markers, t, positions, frame_tracks)
    results = Results(
        t=np.asarray(t, float), frame=frame, marker_xy_mm=markers.xy_mm, marker_rest_mm=frame.to_world(markers.xy_mm),
        is_measurement=is_meas, measured_mm=measured, prior_mm=out["prior_mm"], posterior_mm=out["posterior_mm"],
        prior_std_mm=out["prior_std_mm"], horizons_s=np.asarray(horizons_s, float), ahead_mm=out["ahead_mm"],
        extra=dict(posterior_std_mm=out["posterior_std_mm"], used=out["used"], rejected=out["rejected"],
                   log_likelihood=out["log_likelihood"],
                   tracking_rejected=np.stack([f.rejected for f in frame_tracks]),
                   config_json=np.array(json.dumps(asdict(config)))),
    )
    return RecordingRun(tracks, results, frame_tracks, config, cal, markers)
