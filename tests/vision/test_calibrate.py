"""Stereo calibration from the chessboard pairs of a simulated recording, against the true cameras."""

import cv2
import numpy as np

from vision.calibrate import board_points, calibrate_stereo, find_board
from vision.recording import Recording


def test_calibration_from_chessboards(short_recording):
    rec = Recording(short_recording)
    b = rec.board
    cal, rep = calibrate_stereo(rec.calibration_pairs(), b["cols"], b["rows"], b["square_mm"], rec.image_size)
    ref = rec.calibration
    assert rep.rms_stereo < 0.2 and not rep.pairs_rejected
    for got, true in ((cal.K1[0, 0], ref.K1[0, 0]), (cal.K1[1, 1], ref.K1[1, 1]),
                      (cal.K2[0, 0], ref.K2[0, 0]), (cal.K2[1, 1], ref.K2[1, 1])):
        assert abs(got / true - 1) < 0.005
    assert abs(cal.baseline_mm / ref.baseline_mm - 1) < 0.005
    # found corners against cv2.projectPoints of the true board poses
    poses = np.load(short_recording / "calibration" / "board_poses.npz")
    obj = board_points(b["cols"], b["rows"], b["square_mm"]).astype(np.float64)
    left, _ = rec.calibration_pairs()[0]
    corners = find_board(cv2.imread(str(left), cv2.IMREAD_GRAYSCALE), b["cols"], b["rows"])
    true = ref.project(obj @ poses["R"][0].T + poses["t"][0], "left")
    assert np.median(np.linalg.norm(corners - true, axis=1)) < 0.1
