"""A live frame's pieces: the window of the last frames against a plain list, and the model's
predictions at whole frames ahead against the whole run's (:func:`estimator.run.ahead.ahead_predictions`)."""

import numpy as np

from app.pipeline import marker_geometry
from app.pipeline.run import tracks_measurement
from estimator import MembraneEstimator, ModelParams
from estimator.filter.health import HealthMonitor
from estimator.online.acquisition import Acquisition
from estimator.run.ahead import ahead_predictions
from estimator.run.live_step import Bundle, FrameRow, FrameStepper, Window
from tests.conftest import synthetic_tracks


def _row(t, M, H, rng):
    return FrameRow(t=t, prior=rng.normal(size=M), prior_std=np.ones(M), post=rng.normal(size=M),
                    post_std=np.ones(M), used=np.zeros(M, bool), rejected=np.zeros(M, bool), ll=0.0, nis=np.nan,
                    state=np.zeros(3), omega_hz=rng.normal(size=1), omega_std_hz=np.zeros(1), omega_ref=np.zeros(2),
                    health=0, model=rng.normal(size=(H, M)), model_std=np.ones((H, M)))


def test_window_holds_the_last_frames_as_a_list_would():
    rng = np.random.default_rng(1)
    win, ref = Window(7, 3, 2, 1), []
    for k in range(40):
        row = _row(float(k), 3, 2, rng)
        win.push(row)
        ref = (ref + [row])[-7:]
        if k % 9 == 4:                                   # a handover replaces the last frames
            new = [_row(r.t, 3, 2, rng) for r in ref[-3:]]
            win.replace_last(new)
            ref[-3:] = new
        np.testing.assert_array_equal(win.view(win.t), [r.t for r in ref])
        np.testing.assert_array_equal(win.view(win.post), np.stack([r.post for r in ref]))
        np.testing.assert_array_equal(win.view(win.omega), np.stack([r.omega_hz for r in ref]))
        np.testing.assert_array_equal(win.view(win.model), np.stack([r.model for r in ref], axis=1))


def test_model_predictions_at_whole_frames_are_the_whole_runs():
    tracks, *_ = synthetic_tracks(F=300, n=16, seed=4)
    geo = marker_geometry(tracks)
    cfg = geo.config(tracks_measurement(tracks, n_measurement=12), ModelParams(acquire_s=None))
    est = MembraneEstimator(cfg)
    states = []
    for k, tk in enumerate(tracks.t[:120]):
        est.estimate(tk)
        est.update(geo.measured_mm[k][list(cfg.measurement)], None, tk)
        states.append(est.x.copy())
    states = np.array(states)
    leads = np.array([0, 1, 5, 20])
    stepper = FrameStepper(cfg, leads, 1 / 72)
    b = Bundle(est, Acquisition(cfg), HealthMonitor(4))
    mean, std = stepper.model_ahead(b, float(tracks.t[119]), states[-1], est.omega_ref.copy())
    t = np.arange(140) / 72
    full = np.vstack([states, np.zeros((20, states.shape[1]))])
    ref = ahead_predictions(est, t, full, leads / 72)
    for h, L in enumerate(leads):
        np.testing.assert_allclose(mean[h], ref[h, 119 + L], rtol=0, atol=1e-9)
    assert np.all(std[1:] >= std[0] - 1e-12) and np.all(np.isfinite(std))
