"""A point model shown as B in a session (app/session/points.py), against closed forms: a point
model that is a fixed Fourier series (no drift, no AR, a measurement noise far above the
motion) predicts that series at every marker, whatever it measures."""

import numpy as np
import pytest

from app.session import Session
from app.session.points import point_comparison
from estimator.points.model import PointModel
from formats import save_tracks

from ...conftest import synthetic_tracks

F_HZ = 0.9


def _fourier_model(n, dt, mean, direction):
    """Every marker at ``mean[m] + direction * (0.7 cos wt + 0.4 sin wt)``, measured at markers 0-2."""
    state0 = np.array([[0.7, -0.4, 0.0]])                    # (a1, -b1, level)
    return PointModel(dt_s=dt, t0_s=0.0, f_cardiac_hz=F_HZ, f_resp_hz=None, n_tp=1, n_tr=0, n_sb=0,
                      measurement=(0, 1, 2), mean_mm=mean.reshape(-1), basis=np.tile(direction, n)[:, None],
                      residual_var_mm2=np.zeros(3 * n), ar=np.zeros((1, 0)), sigma_ar_mm=np.zeros(1),
                      state0=state0, sigma_theta=0.0, sigma_level=0.0, sigma_v_mm=1e5)


def test_a_point_model_is_drawn_and_scored_in_the_sessions_frame(tmp_path):
    tracks, frame, xy, u = synthetic_tracks(F=300, n=40)
    path = tmp_path / "tracks.npz"
    save_tracks(path, tracks)
    s = Session(path, log=lambda *a: None)
    rest = frame.to_world(xy)                                 # (n, 3)
    direction = np.array([0.0, 0.6, 0.8])                    # not along the normal: B moves sideways too
    model = _fourier_model(40, float(tracks.t[1] - tracks.t[0]), rest, direction)
    b = point_comparison(s, model, "fourier.json")
    w = 2 * np.pi * F_HZ * tracks.t
    series = 0.7 * np.cos(w) + 0.4 * np.sin(w)
    expected = rest[None] + series[:, None, None] * direction          # (F, n, 3)
    np.testing.assert_allclose(b.run.position_prior_mm, expected, atol=1e-6)
    # its deflection: the distance from the session's plane along the session's normal
    fr = s.frame
    np.testing.assert_allclose(b.run.prior_mm, (expected - fr.center_mm) @ fr.normal, atol=1e-6)
    assert b.is_measurement.tolist() == [True] * 3 + [False] * 37
    # scored against the measurements at its held-out markers (no truth in a tracks file), after the start-up
    assert b.metrics.reference == "measured"
    late = s.t >= s.t[0] + b.metrics.skip_s
    err = np.abs(b.run.prior_mm - s.measured)[late][:, ~b.is_measurement]
    assert b.metrics.held_out.mean == pytest.approx(np.nanmean(err), rel=1e-6)
    assert "fourier.json" in b.describe() and "[3, 4, 5, 6" in b.describe()


def test_a_point_model_of_other_markers_is_refused(tmp_path):
    tracks, frame, xy, u = synthetic_tracks(F=100, n=40)
    path = tmp_path / "tracks.npz"
    save_tracks(path, tracks)
    s = Session(path, log=lambda *a: None)
    model = _fourier_model(5, float(tracks.t[1] - tracks.t[0]), np.zeros((5, 3)), np.array([0.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="fitted to 5 markers.*has 40"):
        point_comparison(s, model)
    with pytest.raises(ValueError, match="expected a PointModel"):
        point_comparison(s, s.model)
