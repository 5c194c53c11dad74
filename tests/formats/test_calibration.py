"""The calibration file (cv2.FileStorage): round trip, epipolar geometry, atomic writes."""

import cv2
import numpy as np
import pytest

from formats.calibration import CalibrationError, StereoCalibration, load_calibration, save_calibration


def _calibration(size=(64, 48)):
    K = np.array([[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.0, -0.2, 0.01]))[0]
    return StereoCalibration(K, np.array([-0.1, 0.01, 0, 0, 0]), K, np.zeros(5), R, np.array([-80.0, 0.5, 2.0]), size)


def test_calibration_round_trip(tmp_path):
    cal = _calibration()
    save_calibration(tmp_path / "c.yaml", cal)
    back = load_calibration(tmp_path / "c.yaml")
    np.testing.assert_allclose(back.K1, cal.K1)
    np.testing.assert_allclose(back.D1, cal.D1)
    assert back.image_size == (64, 48)
    # E = [T]x R: x_r^T E x_l = 0 for the normalised projections of any point
    X = np.array([3.0, 4.0, 250.0])
    xl = X / X[2]
    Xr = cal.R @ X + cal.T
    assert abs((Xr / Xr[2]) @ back.essential_matrix @ xl) < 1e-9


def test_fundamental_matrix_on_exact_projections():
    """x_r^T F x_l = 0 for exact pixel projections of 3-D points, F has rank 2, and its epipolar
    lines (cv2.computeCorrespondEpilines) pass through the corresponding points."""
    cal = _calibration((320, 320))
    X = np.random.default_rng(0).normal(size=(30, 3)) * [40, 40, 20] + [0, 0, 300]
    pl = X @ cal.K1.T
    pl = pl[:, :2] / pl[:, 2:]
    pr = (X @ cal.R.T + cal.T) @ cal.K2.T
    pr = pr[:, :2] / pr[:, 2:]
    hl, hr = np.column_stack([pl, np.ones(30)]), np.column_stack([pr, np.ones(30)])
    assert np.abs(np.einsum("ij,jk,ik->i", hr, cal.fundamental_matrix, hl)).max() < 1e-12
    assert np.linalg.svd(cal.fundamental_matrix, compute_uv=False)[2] < 1e-12
    lines = cv2.computeCorrespondEpilines(pl.reshape(-1, 1, 2), 1, cal.fundamental_matrix).reshape(-1, 3)
    assert np.abs(np.einsum("ij,ij->i", lines, hr)).max() < 1e-6   # distances in px


def test_save_is_atomic_and_names_a_missing_folder(tmp_path):
    path = tmp_path / "c.yaml"
    save_calibration(path, _calibration())
    before = path.read_bytes()
    with pytest.raises(OSError, match="does not exist"):
        save_calibration(tmp_path / "missing" / "c.yaml", _calibration())
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.yaml"]  # no temporary file left behind


def test_broken_calibration_files(tmp_path):
    with pytest.raises(CalibrationError, match="no such file"):
        load_calibration(tmp_path / "absent.yaml")
    (tmp_path / "b.yaml").write_text("%YAML:1.0\n---\nimage_width: 64\n")
    with pytest.raises(CalibrationError, match="image_height"):
        load_calibration(tmp_path / "b.yaml")
