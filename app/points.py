"""The point model in the headless pipeline: tracks of points without a rim (real hearts).

``membrane fit TRACKS`` on tracks without a membrane frame identifies the point model
(:mod:`estimator.points.model`, :func:`estimator.points.fit.fit_points`) and writes it as a
parameters file with ``"kind": "points"``; ``membrane run`` and ``membrane evaluate`` given
such a file run it (:func:`run_point_tracks`). The results carry the spec's 3-D positions
and, as every results file, the deflections along the normal of the plane fitted through
the markers' mean positions (the projections of the 3-D predictions).
"""

from __future__ import annotations

import numpy as np

from estimator.points.model import PointModel
from estimator.points.run import run_points
from estimator.run.calibration import ahead_std, innovation_scale
from formats import Results, Tracks, fit_frame_to_points

__all__ = ["run_point_tracks", "point_results", "membrane_positions"]


def point_results(model: PointModel, run, tracks: Tracks) -> Results:
    """The results file of a point-model run: 3-D positions, and their deflections along the
    normal of the plane through the markers' mean positions (the tracks' frame, if any)."""
    pos = tracks.position_mm
    seen = np.isfinite(pos).all(axis=-1)
    with np.errstate(invalid="ignore"):
        mean_pos = np.nanmean(np.where(seen[..., None], pos, np.nan), axis=0)
    mean_pos = np.where(np.isfinite(mean_pos), mean_pos, model.mean_mm.reshape(-1, 3))
    frame = tracks.frame if tracks.frame is not None else fit_frame_to_points(mean_pos)
    xy, _ = frame.to_membrane(mean_pos)
    n = frame.normal

    def defl(p):
        return frame.to_membrane(p)[1]

    model_std = np.sqrt(np.maximum(np.einsum("i,fmij,j->fm", n, run.prior_cov_mm2, n), 0.0))
    post_std = np.sqrt(np.maximum(np.einsum("i,fmij,j->fm", n, run.posterior_cov_mm2, n), 0.0))
    is_meas = np.zeros(model.n_markers, bool)
    is_meas[list(model.measurement)] = True
    measured = np.where(seen, defl(pos), np.nan)
    prior, ahead = defl(run.prior_mm), defl(run.ahead_mm)
    # the reported sigma, as the membrane model's: the model's scaled by the run's recent innovations
    # along the normal (estimator.run.calibration); the whole covariance with it
    meas = list(model.measurement)
    scale = innovation_scale(tracks.t, measured[:, meas], prior[:, meas], model_std[:, meas], run.used[:, meas])
    std = model_std * scale[:, None]
    return Results(
        t=tracks.t, frame=frame, marker_xy_mm=xy, marker_rest_mm=frame.to_world(xy), is_measurement=is_meas,
        measured_mm=measured, prior_mm=prior, posterior_mm=defl(run.posterior_mm), prior_std_mm=std,
        horizons_s=run.horizons_s, ahead_mm=ahead, log_likelihood=run.log_likelihood, nis=run.nis,
        ahead_std_mm=ahead_std(tracks.t, run.horizons_s, measured, ahead, std, run.used, is_meas),
        params_json=model.to_json(), posterior_std_mm=post_std, used=run.used,
        rejected=np.zeros_like(run.used), position_prior_mm=run.prior_mm, position_posterior_mm=run.posterior_mm,
        position_ahead_mm=run.ahead_mm, position_prior_cov_mm2=run.prior_cov_mm2 * (scale ** 2)[:, None, None, None],
        prior_std_scale=scale, locked=run.locked,
        omega_hz=np.tile([model.f_cardiac_hz] + ([model.f_resp_hz] if model.f_resp_hz else []), (tracks.n_frames, 1)),
        extra={"marker_index": np.asarray(tracks.extra["marker_index"])} if "marker_index" in tracks.extra else {},
    )


def run_point_tracks(tracks: Tracks, model: PointModel, *, horizons_s=(), log=print):
    """``membrane run TRACKS --params points.json``: the point model's filter over the tracks."""
    if tracks.n_markers != model.n_markers:
        raise ValueError(f"the point model was fitted to {model.n_markers} markers, the tracks have {tracks.n_markers}")
    run = run_points(model, tracks.t, tracks.position_mm, horizons_s=horizons_s)
    if run.joint:
        log("note: some frames see only part of the measured points: the joint filter ran (slower)")
    return point_results(model, run, tracks), run


def membrane_positions(frame, xy: np.ndarray, prior_mm, prior_std_mm, posterior_mm, ahead_mm,
                       sigma_v_mm: float) -> dict:
    """The spec's 3-D positions of a membrane-model run: each marker at its rest point moved
    along the normal by its deflection (the membrane model has no in-plane motion). The
    covariance is the deflection's variance along the normal and, in the plane, the model's
    measurement variance (the lateral motion it does not model is at least that uncertain)."""
    n = frame.normal
    lateral = np.eye(3) - np.outer(n, n)
    cov = (prior_std_mm ** 2)[..., None, None] * np.outer(n, n) + sigma_v_mm ** 2 * lateral
    rest = frame.to_world(xy)                      # (M, 3): every frame's markers move from here along n

    def world(u):
        return rest + u[..., None] * n

    return dict(position_prior_mm=world(prior_mm), position_posterior_mm=world(posterior_mm),
                position_ahead_mm=world(ahead_mm), position_prior_cov_mm2=cov)
