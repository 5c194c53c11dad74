"""The rim and the membrane frame against the simulator's truth."""

import numpy as np

from formats import MembraneFrame
from vision.recording import Recording
from vision.rim import find_rim


def _true_frame(truth):
    return MembraneFrame(truth.membrane_center_mm, truth.membrane_normal, truth.membrane_x_axis, truth.radius_mm)


def test_rim_and_membrane_frame(short_recording):
    rec = Recording(short_recording)
    ks = np.linspace(0, rec.n_frames - 1, 20).astype(int)
    frame, info = find_rim(rec.calibration, [rec.gray(k)[0] for k in ks], [rec.gray(k)[1] for k in ks])
    tf = _true_frame(rec.truth)
    assert np.linalg.norm(frame.center_mm - tf.center_mm) < 0.5
    assert np.degrees(np.arccos(np.clip(frame.normal @ tf.normal, -1, 1))) < 0.5
    assert abs(frame.radius_mm - tf.radius_mm) < 0.5
    np.testing.assert_allclose(frame.x_axis, tf.x_axis, atol=0.01)
    assert info["rms_px"] < 0.5
