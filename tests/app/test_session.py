"""The app's headless session: cached tracking, background re-runs, what the GUI reads."""

import threading
from dataclasses import replace

import numpy as np
import pytest

from app.session import ModelParams, Session


@pytest.fixture(scope="module")
def session(short_recording):
    return Session(short_recording, ModelParams(n_measurement=24), log=lambda *a: None)


def test_frame_view_geometry_and_truth(session):
    v = session.frame_view(80)
    fr = session.frame
    # the mesh lies on the membrane: its deflection is its distance from the rim plane, 0 on the rim
    np.testing.assert_allclose((v.mesh_vertices - fr.center_mm) @ fr.normal, v.mesh_mean, atol=1e-9)
    rim = np.hypot(*session.mesh_xy.T) > fr.radius_mm - 1e-9
    np.testing.assert_allclose(v.mesh_mean[rim], 0.0, atol=1e-9)
    np.testing.assert_allclose(v.mesh_std[rim], 0.0, atol=1e-9)
    # the posterior at the markers is close to the true positions (independent: the simulator)
    err = np.linalg.norm(v.posterior - v.truth, axis=1)
    assert np.median(err) < 0.5
    assert v.is_measurement.sum() == 24


def test_marker_and_point_series(session):
    m = int(np.flatnonzero(~session.current["is_measurement"])[0])
    d = session.marker_series(m)
    ps = session.point_series(session.xy[m])
    np.testing.assert_allclose(ps["mean"], d["posterior"], atol=1e-9)  # a point at the marker is the marker
    late = session.t > 0.5
    assert np.nanmean(np.abs(d["prior"][late] - d["truth"][late])) < 0.6
    # a ray straight down the normal through a membrane point finds that point
    xy = np.array([12.0, -7.0])
    origin = session.frame.to_world(xy, 50.0)
    np.testing.assert_allclose(session.membrane_point(origin, -session.frame.normal), xy, atol=1e-9)
    assert session.membrane_point(session.frame.to_world([80.0, 0.0], 50.0), -session.frame.normal) is None


def test_invalid_model_is_refused_and_the_last_kept(session):
    before = session.params
    with pytest.raises(ValueError, match="collocation points"):
        session.set_params(replace(before, M=3, N=5))       # 33 eigenfunctions, 24 points
    with pytest.raises(ValueError, match="method must be"):
        session.set_params(replace(before, method="magic"))
    with pytest.raises(ValueError, match="mu must be"):
        session.set_params(replace(before, mu=-1.0))
    assert session.params == before


def test_latest_change_wins(session):
    done = []
    ev = threading.Event()

    def listener(gen, error):
        assert error is None
        done.append(gen)
        ev.set()

    session.listeners.append(listener)
    try:
        g1 = session.set_params(replace(session.params, M=2, N=2))
        g2 = session.set_params(replace(session.params, M=1, N=1, method="setpoint"))
        for _ in range(100):
            if g2 in done:
                break
            ev.wait(0.2)
            ev.clear()
        assert g2 in done and g2 > g1
        assert session.params.M == 1 and session.params.method == "setpoint"
        assert session.current["config"].n_ef == 3
    finally:
        session.listeners.remove(listener)
        session.set_params(ModelParams(n_measurement=24), wait=True)


def test_a_failing_run_is_reported_and_the_model_kept(session):
    """Valid-looking values can break the numbers (rho = 1e-9: modes far too fast for the
    frame step): the background run fails, the listeners hear why, the last model stays."""
    before = session.params
    heard = []
    session.listeners.append(lambda gen, err: heard.append(err))
    try:
        session.set_params(replace(before, rho=1e-9), wait=True)
    finally:
        session.listeners.pop()
    assert heard and heard[-1] is not None and "cannot be discretised" in heard[-1]
    assert session.params == before and np.isfinite(session.current["prior_mm"]).all()


def test_more_measurement_points_than_markers_are_clamped(short_recording):
    s = Session(short_recording, ModelParams(n_measurement=500), log=lambda *a: None)
    assert s.params.n_measurement == s.n_markers - 1
    assert (~s.current["is_measurement"]).sum() == 1
