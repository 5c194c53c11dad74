"""What the app reads from a session (app/session/reading.py): a frame's geometry against the truth,
series, world coordinates, colours, the smoothed view, and the panel's metrics as membrane evaluate's."""

import numpy as np
import pytest

from app.session import Selection, Session
from estimator import ModelParams


def d_truth0(session, m):
    """The true position of marker ``m`` at frame 0 (to find its truth row independently)."""
    return session.frame.to_world(session.xy[m], session.truth_deflection[0, m])


def test_frame_view_geometry_and_truth(session):
    v = session.frame_view(80)
    fr = session.frame
    # the mesh lies on the membrane: its deflection is its distance from the rim plane, 0 on the rim
    np.testing.assert_allclose((v.mesh_vertices - fr.center_mm) @ fr.normal, v.mesh_mean, atol=1e-9)
    rim = np.hypot(*session.mesh_xy.T) > fr.radius_mm - 1e-9
    # on the rim the modes vanish: what remains is the residual frame (a plane in x, y: offset and tilts)
    xy = session.mesh_xy[rim]
    A = np.column_stack([np.ones(len(xy)), xy])
    plane, *_ = np.linalg.lstsq(A, v.mesh_mean[rim], rcond=None)
    np.testing.assert_allclose(A @ plane, v.mesh_mean[rim], atol=1e-9)
    assert session.current.config.frame_states and abs(plane[0]) < 1.0
    # ... and so is the standard deviation there: the frame states' alone (the filter's covariance of them)
    run = session.current.run
    P_frame = run.alpha_cov[80][-3:, -3:]
    B = np.column_stack([np.ones(len(xy)), xy / fr.radius_mm])
    np.testing.assert_allclose(v.mesh_std[rim], np.sqrt(np.einsum("ij,jk,ik->i", B, P_frame, B)), rtol=1e-9)
    # the posterior at the markers is close to the true positions (independent: the simulator)
    err = np.linalg.norm(v.posterior - v.truth, axis=1)
    assert np.median(err) < 0.5
    assert v.is_measurement.sum() == 24


def test_marker_and_point_series(session):
    m = int(np.flatnonzero(~session.current.is_measurement)[0])
    d = session.marker_series(m)
    ps = session.point_series(session.xy[m])
    np.testing.assert_allclose(ps.mean, d.posterior, atol=1e-9)  # a point at the marker is the marker
    late = session.t > 0.5
    assert np.nanmean(np.abs(d.prior[late] - d.truth[late])) < 0.6
    # its std is the posterior std the filter reported at the marker (a point at the marker is the marker)
    np.testing.assert_allclose(ps.std, session.current.run.posterior_std_mm[:, m], rtol=1e-9, atol=1e-12)
    # a ray straight down the normal through a membrane point finds that point
    xy = np.array([12.0, -7.0])
    origin = session.frame.to_world(xy, 50.0)
    np.testing.assert_allclose(session.membrane_point(origin, -session.frame.normal), xy, atol=1e-9)
    assert session.membrane_point(session.frame.to_world([80.0, 0.0], 50.0), -session.frame.normal) is None


def test_a_marker_in_world_coordinates_is_its_positions(session):
    """The plot's x, y, z of a marker: measured and true values are the 3-D positions (tracks and
    the simulator's truth, lateral motion included), the model's the 3-D positions the results
    write (position_prior_mm, app.points.membrane_positions); its band the normal's share of the
    reported sigma (the results' prior_std_mm, scaled by the run's innovations)."""
    from app.pipeline import assemble_results

    cur = session.current
    res = assemble_results(cur.run, session.frame, session.xy, session.measured)
    m = int(np.flatnonzero(~cur.is_measurement)[0])
    for c, axis in enumerate("xyz"):
        d = session.marker_coordinate_series(m, axis)
        np.testing.assert_array_equal(d.measured, session.positions[:, m, c])
        np.testing.assert_allclose(d.truth, session.recording.truth.position_mm[
            :, int(np.argmin(np.linalg.norm(session.recording.truth.position_mm[0] - d_truth0(session, m), axis=1))), c])
        np.testing.assert_allclose(d.prior, res.position_prior_mm[:, m, c], atol=1e-9)
        np.testing.assert_allclose(d.prior_std, abs(session.frame.normal[c]) * res.prior_std_mm[:, m])   # as reported
    assert session.marker_coordinate_series(m, "deflection").prior is not None
    with pytest.raises(ValueError, match="coordinate must be one of"):
        session.marker_coordinate_series(m, "w")


def test_frame_view_colours_by_what_is_asked(session):
    v = session.frame_view(40, color_by="std")
    np.testing.assert_array_equal(v.mesh_values, v.mesh_std)
    np.testing.assert_array_equal(session.frame_view(40).mesh_values, v.mesh_mean)
    # "error" colours the held-out markers (the app does): the membrane shows its deflection
    np.testing.assert_array_equal(session.frame_view(40, color_by="error").mesh_values, v.mesh_mean)
    with pytest.raises(ValueError, match="color_by"):
        session.frame_view(40, color_by="curvature")


def test_smoothed_view_is_the_smoother_of_the_current_model(session):
    from estimator.run.smoother import smooth

    session.set_model(ModelParams(), Selection(n_measurement=24), wait=True)
    assert session.frame_view(50, estimate="smoothed").estimate == "filtered"     # not computed yet
    sm = session.smoothed()
    ref = smooth(session.current.config, session.t, session.measured, keep_alpha_cov=True)
    v = session.frame_view(50, estimate="smoothed")
    assert v.estimate == "smoothed"
    psi = session.current.mesh_psi
    np.testing.assert_allclose(v.mesh_mean, psi @ ref.states[50, : session.current.config.n_ef], atol=1e-9)
    np.testing.assert_allclose(session.marker_series(3).smoothed, ref.mean_mm[:, 3], atol=1e-9)
    assert session.smoothed() is sm                                            # computed once per model
    with pytest.raises(ValueError, match="estimate must be"):
        session.frame_view(0, estimate="best")
    session.set_model(session.model.with_method("setpoint"), wait=True)
    with pytest.raises(ValueError, match="augmented"):
        session.smoothed()
    assert session.frame_view(50, estimate="smoothed").estimate == "filtered"
    session.set_model(ModelParams(), Selection(n_measurement=24), wait=True)


def test_panel_metrics_are_membrane_evaluates(short_recording, tmp_path):
    """The panel's numbers are those `membrane evaluate` writes for the same recording and model
    (the same computation, not a second one that could drift). A fresh session: the module's
    shared one has had its model changed by other tests."""
    import json

    from app.cli import main

    session = Session(short_recording, selection=Selection(n_measurement=24), log=lambda *a: None)
    m = session.current.metrics
    assert main(["evaluate", str(short_recording), "--report", str(tmp_path / "ev"), "--n-measurement", "24",
                 "--skip", f"{m.skip_s!r}", "--smooth", "off"]) == 0
    doc = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert doc["reference"] == m.reference == "truth"
    assert doc["paper_table"]["prior_held_out"]["mean"] == pytest.approx(m.held_out.mean, rel=1e-9)
    assert doc["paper_table"]["prior_held_out"]["max"] == pytest.approx(m.held_out.max, rel=1e-9)
    assert doc["paper_table"]["prior_measurement"]["mean"] == pytest.approx(m.measurement.mean, rel=1e-9)
    assert doc["calibration"]["prior_held_out"]["within_1sigma"] == pytest.approx(m.within_1sigma, rel=1e-9)
    # the 3-D distance holds the deflection error and more (the frame's and the in-plane errors)
    assert m.held_out_3d.mean >= 0.9 * m.held_out.mean
