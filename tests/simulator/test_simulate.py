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


def test_a_textured_recording_names_its_points_and_draws_no_markers(textured_recording, validate_format):
    import json

    from vision.markers import MarkerParams, detect_markers

    rec = Recording(textured_recording)
    meta = json.loads((textured_recording / "recording.json").read_text())
    assert meta["membrane"]["surface"] == "texture" and rec.meta.surface == "texture"
    truth = rec.truth
    assert np.array_equal(rec.meta.points_xy_mm, truth.marker_xy_mm)     # the truth is at the points of interest
    left, right = rec.gray(10)
    assert len(detect_markers(left, MarkerParams(diameter_px=10.9))) <= 2
    # the texture moves with the membrane: the same material point looks the same in both cameras
    from formats import MembraneFrame
    from vision.patches import Projector, masked_ncc, patch_offsets, sample_side

    tf = MembraneFrame(truth.membrane_center_mm, truth.membrane_normal, truth.membrane_x_axis, truth.radius_mm)
    cal = rec.calibration
    off = patch_offsets(cal, tf, 6)
    proj = Projector(cal, tf, truth.marker_xy_mm, off, 15.0, 1.0)
    both = truth.visible_left[10] & truth.visible_right[10]
    a, ma = sample_side(proj, left.astype(np.float32), 0, truth.deflection_mm[10], 250)
    b, mb = sample_side(proj, right.astype(np.float32), 1, truth.deflection_mm[10], 250)
    r = masked_ncc(a, b, ma & mb)
    assert np.median(r[both]) > 0.9
    validate_format(textured_recording)
