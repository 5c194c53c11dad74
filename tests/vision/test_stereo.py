"""Stereo matching and triangulation against OpenCV references."""

import cv2
import numpy as np

from formats.calibration import StereoCalibration
from vision.stereo import sampson_distance, triangulate, undistort


def _cal():
    K = np.array([[650.0, 0, 160.2], [0, 652.0, 158.9], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.01, -0.27, 0.005]))[0]
    return StereoCalibration(K, np.array([-0.08, 0.05, 0.0005, -0.0003, 0.0]), K, np.array([-0.07, 0.04, 0, 0, 0.0]),
                             R, np.array([-78.0, 0.4, 20.0]), (320, 320))


def test_triangulation_recovers_exact_points():
    cal = _cal()
    X = np.random.default_rng(0).normal(size=(25, 3)) * [30, 30, 10] + [0, 0, 300]
    xl = undistort(cal.project(X, "left"), cal.K1, cal.D1)
    xr = undistort(cal.project(X, "right"), cal.K2, cal.D2)
    np.testing.assert_allclose(triangulate(cal, xl, xr), X, atol=1e-6)


def test_sampson_distance_against_epiline_distances():
    """Sampson's distance combines the two one-sided point-to-epipolar-line distances:
    1 / d_S^2 = 1 / d_right^2 + 1 / d_left^2 (both from cv2.computeCorrespondEpilines)."""
    cal = _cal()
    rng = np.random.default_rng(1)
    xl = rng.uniform(50, 270, (6, 2))
    xr = rng.uniform(50, 270, (5, 2))
    lines_r = cv2.computeCorrespondEpilines(xl.reshape(-1, 1, 2), 1, cal.fundamental_matrix).reshape(-1, 3)
    lines_l = cv2.computeCorrespondEpilines(xr.reshape(-1, 1, 2), 2, cal.fundamental_matrix).reshape(-1, 3)
    d_right = np.abs(lines_r @ np.column_stack([xr, np.ones(5)]).T)        # (6, 5)
    d_left = np.abs(lines_l @ np.column_stack([xl, np.ones(6)]).T).T       # (6, 5)
    np.testing.assert_allclose(sampson_distance(cal.fundamental_matrix, xl, xr), 1 / np.sqrt(1 / d_right**2 + 1 / d_left**2), rtol=1e-9)
