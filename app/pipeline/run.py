"""Running a plan: measurements in, the estimator over every frame, results out.

Both kinds of input go through the one frame loop :func:`estimator.run_filter`: a tracks file
supplies the measured deflections as an array, a recording supplies them frame by frame from
the model-guided tracker (Fig. 4 of the paper). What runs is decided in :mod:`app.pipeline.plan`;
this module places the markers (:func:`marker_geometry`), runs, and assembles the results file
(:func:`assemble_results`, in the reported rim frame :func:`reported_frame`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from estimator import FilterRun, MembraneConfig, ModelParams, run_filter, select_measurement
from estimator.run.calibration import run_ahead_std, run_scale
from estimator.run.conformal import run_intervals
from estimator.run.smoother import filter_and_smooth, smooth
from formats import MembraneFrame, Results, Tracks
from vision.calibrate import calibrate_stereo

from ..points import membrane_positions
from .geometry import MarkerGeometry, make_config, marker_geometry, reported_frame
from .plan import RunPlan, is_recording
from .surfaces import Points, RecordingVision, padded, placed_points, recording_vision

__all__ = ["tracks_measurement", "recording_setup", "measured_deflections", "MarkerGeometry", "RunResult", "marker_geometry", "make_config", "assemble_results", "reported_frame",
           "run_warnings", "smoothed_run", "run_tracks", "run_recording", "run_plan", "recording_calibration",
           "track_only"]


@dataclass(frozen=True, eq=False)
class RunResult:
    """A run's result: the results file and everything behind it.

    Attributes
    ----------
    results : formats.Results
        What ``membrane run`` writes.
    filter : estimator.FilterRun
        Everything the filter computed (states, covariances if kept, log-likelihoods).
    config : estimator.MembraneConfig
    tracks : formats.Tracks
        The measured marker positions (for a recording: with the image measurements in
        ``extra``, as ``membrane track`` writes them).
    frame_tracks : list of vision.FrameTracks or None
        Recordings only: per frame, the measured and predicted image positions and windows.
    calibration : formats.calibration.StereoCalibration or None
        Recordings only.
    markers : vision.MarkerMap or None
        Recordings only: the tracked markers' rest positions.
    """

    results: Results
    filter: FilterRun
    config: MembraneConfig
    tracks: Tracks
    frame_tracks: list | None = None
    calibration: object | None = None
    markers: object | None = None


def run_warnings(results: Results) -> list[str]:
    """What a run's results say went wrong, in words (empty when nothing): measurements the
    gate refused wholesale, estimates that ran away from the measurements, innovations far
    larger than the model expects."""
    out = []
    meas = results.is_measurement
    offered = np.isfinite(results.measured_mm[:, meas])
    n_off = int(offered.sum())
    if results.used is not None and n_off:
        used = int(results.used[:, meas].sum())
        if used < 0.5 * n_off:
            out.append(f"only {used} of {n_off} offered measurements entered the filter ({100 * used / n_off:.0f} %): "
                       "the gate (--gate) or the tracking refused the rest")
    seen = results.measured_mm[np.isfinite(results.measured_mm)]
    if seen.size:
        scale = max(float(np.ptp(seen)), 1e-3)
        worst = float(np.nanmax(np.abs(results.posterior_mm))) if np.isfinite(results.posterior_mm).any() else 0.0
        if worst > 10 * scale + 10.0:
            out.append(f"the estimate reaches {worst:.3g} mm against measurements spanning {scale:.3g} mm: the filter "
                       "diverged (the setpoint method is prone to it; try --method augmented or a smaller sigma_w)")
    if results.nis is not None and results.used is not None:
        m = results.used[:, meas].sum(axis=1)
        ok = (m > 0) & np.isfinite(results.nis)
        if ok.sum() > 10:
            r = float(np.median(results.nis[ok] / m[ok]))
            if r > 30:
                out.append(f"the innovations are {np.sqrt(r):.0f} times larger than the model expects (median NIS per "
                           f"measurement {r:.3g}): sigma_v or the process noise is far too small for these data")
    return out


def smoothed_run(config: MembraneConfig, t: np.ndarray, measured: np.ndarray, *, log=print):
    """The RTS-smoothed run (:func:`estimator.run.smoother.smooth`), or None with the reason logged
    where it does not apply (the setpoint method, too long a run for memory)."""
    try:
        return smooth(config, t, measured)
    except ValueError as e:
        log(f"not smoothed: {e}")
        return None


def assemble_results(run: FilterRun, frame: MembraneFrame, xy: np.ndarray, measured: np.ndarray, *,
                     tracking_rejected: np.ndarray | None = None, smoothed=None, seen_from=None,
                     measured_positions: np.ndarray | None = None) -> Results:
    """The results file of a run: the one place it is assembled. ``measured_positions`` (F, M, 3):
    the measured 3-D positions, which the calibrated 3-D balls are scored against
    (:func:`estimator.run.conformal.run_intervals`)."""
    cfg = run.config
    is_meas = np.zeros(cfg.n_markers, bool)
    is_meas[list(cfg.measurement)] = True
    xy = np.asarray(xy, float)
    # the reported sigma: the model's, scaled by the run's recent innovations (estimator.run.calibration)
    scale = run_scale(run, measured)
    prior_std = run.prior_std_mm * scale[:, None]
    # the 3-D positions from the frame the deflections were measured in (they do not depend on it)
    positions = membrane_positions(frame, xy, run.prior_mm, prior_std, run.posterior_mm,
                                   run.ahead_mm, cfg.sigma_v_mm)
    out_frame, out_xy, shift = reported_frame(run, frame, xy, seen_from=seen_from)

    def moved(u):
        return None if u is None else u - shift

    intervals = run_intervals(run.t, run.horizons_s, measured, run.prior_mm, run.ahead_mm, cfg.measurement,
                              posterior=run.posterior_mm, measured_positions=measured_positions,
                              position_prior=positions["position_prior_mm"], position_ahead=positions["position_ahead_mm"],
                              position_posterior=positions["position_posterior_mm"])
    return Results(
        t=run.t, frame=out_frame, marker_xy_mm=out_xy, marker_rest_mm=out_frame.to_world(out_xy),
        is_measurement=is_meas, measured_mm=moved(measured), prior_mm=moved(run.prior_mm),
        posterior_mm=moved(run.posterior_mm), prior_std_mm=prior_std, prior_std_scale=scale,
        horizons_s=run.horizons_s,
        ahead_mm=moved(run.ahead_mm), ahead_std_mm=run_ahead_std(run, measured, prior_std),
        log_likelihood=run.log_likelihood, rejected=run.rejected,
        params_json=cfg.to_json(), posterior_std_mm=run.posterior_std_mm, used=run.used,
        tracking_rejected=tracking_rejected, omega_hz=run.omega_hz, omega_std_hz=run.omega_std_hz, nis=run.nis,
        health=run.health, smoothed_mm=None if smoothed is None else moved(smoothed.mean_mm),
        smoothed_std_mm=None if smoothed is None else smoothed.std_mm,
        locked=run.locked, mu_identified=_mu_rows(run), **positions, extra=intervals,
    )


def _mu_rows(run: FilterRun) -> np.ndarray | None:
    """The results' ``mu_identified`` (K, 4) of the run's identifications (None: there were none)."""
    if not run.mu_identified:
        return None
    return np.array([[tk, mu0, np.nan if mu is None else mu, float(sw)] for tk, mu0, mu, sw in run.mu_identified],
                    float)


def tracks_measurement(tracks: Tracks, *, measurement_markers=None, n_measurement: int | None = None,
                       seed: int = 0) -> tuple[int, ...]:
    """The measurement markers of a run over ``tracks``: :func:`estimator.select_measurement`, never a
    point of interest (the tracks' ``is_point_of_interest``); with points of interest (a textured
    surface's tracks) every other marker unless a number or the markers are given."""
    poi = np.asarray(tracks.extra.get("is_point_of_interest", np.zeros(tracks.n_markers, bool)), bool)
    if poi.shape != (tracks.n_markers,):
        raise ValueError(f"the tracks' is_point_of_interest has shape {poi.shape}, expected ({tracks.n_markers},)")
    if not poi.any():
        return select_measurement(tracks.n_markers, markers=measurement_markers, n_measurement=n_measurement,
                                  seed=seed)
    if measurement_markers is not None:
        asked = [int(i) for i in measurement_markers if 0 <= int(i) < poi.size and poi[int(i)]]
        if asked:
            raise ValueError(f"markers {asked} are points of interest (the tracks' is_point_of_interest): they are "
                             "predicted, never measurements")
        return select_measurement(tracks.n_markers, markers=measurement_markers, seed=seed)
    pool = np.flatnonzero(~poi)
    n = pool.size if n_measurement is None else n_measurement
    return tuple(int(pool[i]) for i in select_measurement(pool.size, n_measurement=n, seed=seed))


def run_tracks(tracks: Tracks, model: ModelParams, *, measurement_markers=None, n_measurement: int | None = None,
               seed: int = 0, horizons_s, smooth: bool = True, log=print) -> RunResult:
    """``membrane run`` on tracks: frame, measurement selection, filter, (smoother,) results.
    Without a membrane frame in the file, the rim radius is ``model.radius_margin`` times the
    farthest marker's distance (default 1.25)."""
    geo = marker_geometry(tracks)
    meas = tracks_measurement(tracks, measurement_markers=measurement_markers, n_measurement=n_measurement, seed=seed)
    poi = np.asarray(tracks.extra.get("is_point_of_interest", np.zeros(tracks.n_markers, bool)), bool)
    config = geo.config(meas, model)
    if smooth:          # one forward pass for both where the compiled kernel applies
        run, sm = filter_and_smooth(config, tracks.t, geo.measured_mm, horizons_s=horizons_s, log=log)
    else:
        run, sm = run_filter(config, tracks.t, geo.measured_mm, horizons_s=horizons_s), None
    frame = geo.frame_for(model)
    results = assemble_results(run, frame, geo.xy_mm, geo.measured_mm, smoothed=sm,
                               measured_positions=tracks.position_mm)
    if "marker_index" in tracks.extra:          # markers left out of the file's (seen_markers)
        results.extra["marker_index"] = np.asarray(tracks.extra["marker_index"])
    if poi.any():
        results.extra["is_point_of_interest"] = poi
    return RunResult(results, run, config, tracks)


# ----------------------------------------------------------------------------- recordings
def recording_calibration(rec, *, log=print):
    """The recording's calibration: ``calibration.yaml``, or computed from ``calibration/``."""
    if rec.calibration is not None:
        return rec.calibration, None
    if rec.board is None:
        raise ValueError(f"{rec.path}: no calibration file, and recording.json has no 'board' to calibrate from")
    b = rec.board
    cal, report = calibrate_stereo(rec.calibration_pairs(), b["cols"], b["rows"], b["square_mm"], rec.image_size)
    log(f"calibrated from {len(report.pairs_used)} chessboard pairs: RMS {report.rms_left:.3f} / "
        f"{report.rms_right:.3f} / stereo {report.rms_stereo:.3f} px")
    return cal, report


def _tracks_from(frame, markers, t, frame_tracks) -> Tracks:
    """Tracks of a tracked recording, with the image measurements as extra arrays."""
    extra = dict(
        marker_rest_xy_mm=markers.xy_mm,
        uv_left=np.stack([f.uv_left for f in frame_tracks]),
        uv_right=np.stack([f.uv_right for f in frame_tracks]),
        source=np.stack([f.source for f in frame_tracks]),
    )
    return Tracks(np.asarray(t, float), np.stack([f.position_mm for f in frame_tracks]), frame, extra)


def track_only(rec, *, progress=None, log=print, surface: str = "auto", points_xy=None) -> Tracks:
    """``membrane track``: vision only (each point predicted by its own last measurement). The points
    of interest (texture surfaces: measured too) come first."""
    cal, _ = recording_calibration(rec, log=log)
    vis = recording_vision(rec, cal, surface=surface, points_xy=points_xy, log=log)
    if vis.surface == "markers" and vis.n_poi:      # tracks hold what was measured; markers do not see them
        log(f"note: the {vis.n_poi} points of interest are predicted by 'membrane run', not tracked on a marker "
            "surface: the tracks hold the markers")
        vis = RecordingVision("markers", vis.frame, vis.xy_mm[vis.n_poi:], 0, vis.tracker, vis.markers)
    frame = vis.frame
    log(f"rim: centre {np.round(frame.center_mm, 2).tolist()} mm, radius {frame.radius_mm:.2f} mm; "
        + (f"{len(vis.markers)} markers" if vis.surface == "markers" else f"{len(vis.markers)} texture points")
        + (f", {vis.n_poi} points of interest" if vis.n_poi else ""))
    ft = []
    for k, (left, right) in enumerate(rec.iter_gray()):
        f = vis.tracker.track(left, right, float(rec.t[k]))
        ft.append(f if vis.tracks_all else padded(f, vis.n_poi))
        if progress is not None:
            progress(k + 1, rec.n_frames)
    tracks = _tracks_from(frame, Points(vis.xy_mm), rec.t, ft)
    if vis.n_poi:
        tracks.extra["is_point_of_interest"] = np.arange(vis.xy_mm.shape[0]) < vis.n_poi
    return tracks


def recording_setup(rec, model: ModelParams, *, measurement_markers=None, n_measurement: int | None = None,
                    seed: int = 0, tracker_options: dict | None = None, surface: str = "auto", points_xy=None,
                    log=print):
    """What a run of ``rec`` starts from (:func:`run_recording` and a live run): the calibration, the
    vision (:func:`recording_vision`: the rim, the tracked points, the tracker) and the estimator's
    config, its measurement markers chosen among the tracked points (with a textured surface, all of
    them unless asked otherwise)."""
    cal, _ = recording_calibration(rec, log=log)
    vis = recording_vision(rec, cal, surface=surface, points_xy=points_xy, tracker_options=tracker_options, log=log)
    P = vis.n_poi
    n_tracked = vis.xy_mm.shape[0] - P
    if vis.surface == "texture" and measurement_markers is None and n_measurement is None:
        n_measurement = n_tracked
    meas = tuple(P + i for i in select_measurement(n_tracked, markers=measurement_markers,
                                                   n_measurement=n_measurement, seed=seed))
    return cal, vis, make_config(vis.xy_mm, vis.frame, meas, model)


def measured_deflections(frame: MembraneFrame, ft) -> np.ndarray:
    """A frame's measured deflection of every point (NaN where missing) from its tracks ``ft`` (a
    :class:`vision.FrameTracks` of every point, :func:`padded` where the tracker does not measure
    the points of interest)."""
    out = np.full(ft.measured.shape[0], np.nan)
    if ft.measured.any():
        out[ft.measured] = frame.to_membrane(ft.position_mm[ft.measured])[1]
    return out


def run_recording(rec, model: ModelParams, *, measurement_markers=None, n_measurement: int | None = None,
                  seed: int = 0, horizons_s, progress=None, smooth: bool = True,
                  log=print, tracker_options: dict | None = None, surface: str = "auto",
                  points_xy=None) -> RunResult:
    """``membrane run REC``: calibration, rim and markers (or the surface's texture), model-guided
    tracking, estimation (and the RTS smoother over the tracked measurements).

    ``model`` is used as given (see :func:`frequency_policy` for the recording's hint).
    ``tracker_options`` override fields of :class:`vision.tracking.TrackerParams` (or, for a
    textured surface, :class:`vision.texture.TextureParams`; for benchmarks: e.g.
    ``{"surround_check": False}``). Points of interest (``points_xy``, else the recording's
    ``points_xy_mm``) come first in the results, predicted and never measurements; the measurement
    selection picks among the tracked points after them (with a textured surface, all of them unless
    asked otherwise).
    """
    cal, vis, config = recording_setup(rec, model, measurement_markers=measurement_markers,
                                       n_measurement=n_measurement, seed=seed, tracker_options=tracker_options,
                                       surface=surface, points_xy=points_xy, log=log)
    frame, P = vis.frame, vis.n_poi
    n_markers = vis.xy_mm.shape[0]
    tracker = vis.tracker
    F = rec.n_frames
    measured = np.full((F, n_markers), np.nan)
    frame_tracks = []
    images = rec.iter_gray()
    cols = slice(0, n_markers) if vis.tracks_all else slice(P, n_markers)

    def measure(k, prior, prior_std):
        left, right = next(images)
        ft = tracker.track(left, right, float(rec.t[k]), prior[cols], prior_std[cols])
        ft = ft if vis.tracks_all else padded(ft, P)
        frame_tracks.append(ft)
        measured[k] = measured_deflections(frame, ft)
        if progress is not None:
            progress(k + 1, F)
        return measured[k]

    cv2_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        run = run_filter(config, rec.t, measure=measure, horizons_s=horizons_s)
    finally:
        cv2.setNumThreads(cv2_threads)
        images.close()
    eye = 0.5 * cal.right_center
    xy = vis.xy_mm
    if P:       # the points of interest are where the user named them in the plane the run found
        xy, run = placed_points(run, model, frame, xy, P, measured, horizons_s, eye, log)
        config = run.config
    sm = smoothed_run(config, rec.t, measured, log=log) if smooth else None
    results = assemble_results(run, frame, xy, measured, tracking_rejected=np.stack([f.rejected for f in frame_tracks]),
                               smoothed=sm, seen_from=eye,
                               measured_positions=np.stack([f.position_mm for f in frame_tracks]))
    if P:
        results.extra["is_point_of_interest"] = np.arange(n_markers) < P
    return RunResult(results, run, config, _tracks_from(frame, Points(vis.xy_mm), rec.t, frame_tracks), frame_tracks,
                     cal, vis.markers)


def run_plan(plan: RunPlan, source, *, progress=None, log=print, horizons_s=None, smooth=None) -> RunResult:
    """Run ``plan`` on a :class:`vision.recording.Recording` or :class:`formats.Tracks`
    (:func:`run_recording`, :func:`run_tracks`), at its horizons and smoothing unless given."""
    h = plan.horizons_s if horizons_s is None else tuple(horizons_s)
    sm = plan.smooth if smooth is None else bool(smooth)
    if is_recording(source):
        return run_recording(source, plan.model, horizons_s=h, smooth=sm, progress=progress, log=log,
                             **plan.selection, **plan.vision)
    return run_tracks(source, plan.model, horizons_s=h, smooth=sm, log=log, **plan.selection)
