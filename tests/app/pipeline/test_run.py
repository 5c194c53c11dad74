"""Runs of a plan (app/pipeline/run.py): a run over tracks assembled into its
results, the rim plane the results report, and the run's warnings."""

import json

import numpy as np

from app.pipeline import run_tracks, structure_policy
from estimator import ModelParams
from formats import Tracks, save_results

from ...conftest import synthetic_tracks


def test_run_warnings_name_what_went_wrong():
    from types import SimpleNamespace

    from app.pipeline import run_warnings

    F, M = 40, 3
    measured = np.tile(np.linspace(-1, 1, F)[:, None], (1, M))
    ok = SimpleNamespace(is_measurement=np.array([True, True, False]), measured_mm=measured,
                         used=np.ones((F, M), bool), posterior_mm=measured.copy(), nis=np.full(F, 2.0))
    assert run_warnings(ok) == []
    gated = SimpleNamespace(**{**vars(ok), "used": np.zeros((F, M), bool)})
    assert "0 of 80 offered measurements" in run_warnings(gated)[0]
    runaway = SimpleNamespace(**{**vars(ok), "posterior_mm": 1e6 * measured})
    assert any("diverged" in w for w in run_warnings(runaway))
    inconsistent = SimpleNamespace(**{**vars(ok), "nis": np.full(F, 2 * 400.0)})
    assert any("20 times larger" in w for w in run_warnings(inconsistent))


def test_run_over_tracks_assembles_the_results(tmp_path, validate_format):
    tracks, _, _, u = synthetic_tracks()
    model = ModelParams(M=1, N=0, excitation="modes", omega=2 * np.pi * 0.9, n_tp=1, sigma_w=0.1)
    run = run_tracks(tracks, model, measurement_markers=[0, 1, 2, 3, 4, 5, 6, 7], horizons_s=(0.0, 0.1))
    res = run.results
    save_results(tmp_path / "r.npz", res)
    validate_format(tmp_path / "r.npz")
    assert res.is_measurement.tolist() == [True] * 8 + [False] * 4
    assert json.loads(res.params_json)["M"] == 1 and run.config.model() == model.model()
    np.testing.assert_allclose(res.marker_rest_mm, res.frame.to_world(res.marker_xy_mm))
    late = tracks.t > 1.5
    assert np.abs(res.prior_mm[late, 8:] - u[late, 8:]).mean() < 0.05       # held-out markers, the closed form
    assert res.used[:, 8:].sum() == 0 and res.used.sum() == np.isfinite(res.measured_mm[:, :8]).sum()
    # each prediction ahead has its sigma: never below the reported prior sigma of the frame after the
    # one it was made from (estimator.run.calibration.ahead_std), NaN only before predictions can be scored
    assert res.ahead_std_mm.shape == res.ahead_mm.shape
    j = np.searchsorted(tracks.t, tracks.t - 0.1 + 1e-9, side="right") - 1
    later = (j >= 0) & (tracks.t > 1.0)
    assert np.isfinite(res.ahead_std_mm[1, later]).all()
    assert (res.ahead_std_mm[1, later] >= res.prior_std_mm[j[later] + 1] - 1e-12).all()


def test_results_report_the_plane_the_markers_rest_on_when_the_rim_is_found_off():
    """Tracks of the FEM membrane (the simulator's independent solver) whose frame is 0.3 mm behind
    the true rim plane and tilted 0.3 degrees, as an edge-profile rim can be on a foreign render:
    the results report the plane moved by the residual frame states, within 0.05 mm and 0.05
    degrees of the truth, and their deflections are the truth's (what an evaluator that compares
    deflections directly sees), while the 3-D positions do not depend on the frame."""
    from scipy.spatial.transform import Rotation

    from formats import MembraneFrame
    from tests.estimator.filter.test_estimator import _fem_markers

    scene, t, pos, u_true = _fem_markers()
    fr = scene.frame
    rng = np.random.default_rng(3)
    noisy = pos + rng.normal(0, 0.05, pos.shape)
    noisy[rng.uniform(size=pos.shape[:2]) < 0.5] = np.nan
    normal = Rotation.from_rotvec(np.deg2rad(0.3) * fr.y_axis).apply(fr.normal)
    off = MembraneFrame.from_plane(fr.center_mm - 0.3 * fr.normal, normal, fr.radius_mm)
    model = ModelParams(omega=2 * np.pi * scene.preset.heart_hz, frequency="fixed", sigma_v_mm=0.05)
    model = structure_policy(model, rimless=False)               # what `membrane run` gives tracks with a frame
    assert model.frame_states
    out = run_tracks(Tracks(t, noisy, off), model, n_measurement=30, smooth=False, horizons_s=(1 / 72,))
    res = out.results
    n = res.frame.normal
    offset = (res.frame.center_mm - fr.center_mm) @ fr.normal
    assert abs(offset) < 0.05, offset
    assert np.degrees(np.arccos(min(1.0, n @ fr.normal))) < 0.05
    held = ~res.is_measurement
    late = t >= 4.0
    # the marker coordinates the results give are the truth's, in the reported frame
    assert np.abs(res.marker_xy_mm - fr.to_membrane(fr.to_world(scene.marker_xy))[0]).max() < 0.1
    direct = np.abs(res.prior_mm[late][:, held] - u_true[late][:, held]).mean()
    in_off = np.abs(off.to_membrane(pos)[1] - u_true)[late][:, held].mean()   # what the off frame alone adds
    assert in_off > 0.25 and direct < 0.12, (direct, in_off)
    # the 3-D positions are the same as those of the frame the deflections were measured in
    p3 = np.linalg.norm(res.position_prior_mm[late][:, held] - pos[late][:, held], axis=-1).mean()
    assert p3 < 0.12


def test_a_rim_found_off_along_the_line_of_sight_is_moved_back_along_it():
    """A rim triangulated 2.2 mm too deep along the line of sight (a disparity bias), and tilted: the
    plane the frame states give is the true one (closed form), and the reported centre is the true
    centre only when moved along the line of sight; along the normal it lands beside it."""
    from types import SimpleNamespace

    from app.pipeline.geometry import reported_frame
    from formats import MembraneFrame

    eye = np.array([40.0, 0.0, 0.0])
    true = MembraneFrame.from_plane([-1.6, -2.3, 301.3], [-0.074, 0.033, -0.997], 60.0)
    sight = (true.center_mm - eye) / np.linalg.norm(true.center_mm - eye)
    rim = MembraneFrame.from_plane(true.center_mm + 2.2 * sight, [-0.108, 0.026, -0.994], 60.0)
    # the true plane in the rim's coordinates: u = o + tx x / a + ty y / a, exactly (a plane)
    xy = np.random.default_rng(0).uniform(-40, 40, (50, 2))
    rxy, ru = rim.to_membrane(true.to_world(xy))
    A = np.column_stack([np.ones(len(xy)), rxy / rim.radius_mm])
    o, tx, ty = np.linalg.lstsq(A, ru, rcond=None)[0]
    run = SimpleNamespace(config=SimpleNamespace(frame_states=True), states=np.array([[0.0, o, tx, ty]]))
    moved, _, _ = reported_frame(run, rim, xy, seen_from=eye)
    assert np.degrees(np.arccos(min(1.0, moved.normal @ true.normal))) < 1e-6
    assert np.linalg.norm(moved.center_mm - true.center_mm) < 1e-6
    along_normal, _, _ = reported_frame(run, rim, xy)
    assert abs((along_normal.center_mm - true.center_mm) @ true.normal) < 1e-6      # the same plane ...
    assert np.linalg.norm(along_normal.center_mm - true.center_mm) > 0.1             # ... another centre


def test_tracks_measurement_never_picks_a_point_of_interest():
    import pytest

    from app.pipeline.run import tracks_measurement

    tracks, *_ = synthetic_tracks(F=30, n=12)
    assert tracks_measurement(tracks, n_measurement=5, seed=1) == __import__("estimator").select_measurement(
        12, n_measurement=5, seed=1)                              # without points of interest: as before
    poi = np.zeros(12, bool)
    poi[:4] = True
    tracks.extra["is_point_of_interest"] = poi
    assert tracks_measurement(tracks) == tuple(range(4, 12))      # a textured surface's: every other marker
    some = tracks_measurement(tracks, n_measurement=3, seed=2)
    assert len(some) == 3 and min(some) >= 4
    with pytest.raises(ValueError, match=r"markers \[1\] are points of interest"):
        tracks_measurement(tracks, measurement_markers=[1, 6])
    tracks.extra["is_point_of_interest"] = poi[:5]
    with pytest.raises(ValueError, match="is_point_of_interest has shape"):
        tracks_measurement(tracks)
