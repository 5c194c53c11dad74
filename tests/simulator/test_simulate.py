"""Simulated recordings: the spec, and the truth against a finer solver."""

import numpy as np

from simulator import build_scene, run_physics
from vision.recording import Recording


def test_recording_follows_the_spec(short_recording, validate_format):
    validate_format(short_recording)
    rec = Recording(short_recording)
    assert rec.n_frames == 108 and rec.image_size == (320, 320)
    tr = rec.truth
    assert tr.position_mm.shape == (108, 40, 3)
    assert len(rec.calibration_pairs()) == 14
    scene = build_scene("paper", 3)
    left, right = scene.cameras
    np.testing.assert_allclose(rec.calibration.K1, left.K)
    np.testing.assert_allclose(rec.calibration.R, right.R)
    np.testing.assert_allclose(rec.calibration.T, right.t)
    # the truth positions are the membrane frame applied to (x, y, deflection)
    np.testing.assert_allclose(tr.position_mm, scene.frame.to_world(
        np.broadcast_to(tr.marker_xy_mm, (108, 40, 2)), tr.deflection_mm), atol=1e-9)


def test_truth_deflections_agree_with_a_finer_solver(short_recording):
    rec = Recording(short_recording)
    tr = rec.truth
    fine = build_scene("paper", 3, fem_h_mm=1.0)
    fields, _ = run_physics(fine, tr.t[::12], progress=False)
    u_fine = fields @ fine.mesh.interpolation(tr.marker_xy_mm).T.toarray()
    assert np.abs(tr.deflection_mm).max() > 5
    np.testing.assert_allclose(tr.deflection_mm[::12], u_fine, atol=0.05)
