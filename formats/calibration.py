"""Stereo calibration: the ``calibration.yaml`` of the spec, read and written by ``cv2.FileStorage``.

Nodes: ``image_width``, ``image_height``, ``K1``, ``D1``, ``K2``, ``D2`` (OpenCV's camera
model), ``R`` (3x3) and ``T`` (3x1, mm) with ``X_right = R X_left + T`` as
``cv2.stereoCalibrate`` returns them. ``E`` and ``F`` are written for convenience and
recomputed on reading.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from .npz import output_mode

__all__ = ["StereoCalibration", "CalibrationError", "load_calibration", "save_calibration", "skew"]

_DIST_SIZES = (4, 5, 8, 12, 14)


class CalibrationError(ValueError):
    """A calibration file that does not follow the spec."""


def skew(v) -> np.ndarray:
    """Cross-product matrix ``[v]_x`` of shape (3, 3)."""
    x, y, z = np.asarray(v, dtype=np.float64).ravel()
    return np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])


@dataclass(frozen=True, eq=False)
class StereoCalibration:
    """Intrinsics of both cameras and the right camera's pose in the left (world) frame.

    Attributes
    ----------
    K1, K2 : ndarray of shape (3, 3)
    D1, D2 : ndarray of shape (n,), n in (4, 5, 8, 12, 14)
    R : ndarray of shape (3, 3)
    T : ndarray of shape (3,), mm
    image_size : tuple (width, height), px
    """

    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    image_size: tuple[int, int]

    @cached_property
    def essential_matrix(self) -> np.ndarray:
        """Essential matrix ``E = [T]_x R`` (x_right^T E x_left = 0 for normalised points)."""
        return skew(self.T) @ self.R

    @cached_property
    def fundamental_matrix(self) -> np.ndarray:
        """Fundamental matrix ``F`` (pixels; for undistorted points): ``K2^-T E K1^-1``."""
        F = np.linalg.inv(self.K2).T @ self.essential_matrix @ np.linalg.inv(self.K1)
        return F / np.linalg.norm(F)

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.T))

    @property
    def right_center(self) -> np.ndarray:
        """The right camera's centre in the world frame, ``-R^T T``."""
        return -self.R.T @ self.T

    def projection_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """``P1 = K1 [I | 0]`` and ``P2 = K2 [R | T]`` (for undistorted pixels)."""
        P1 = self.K1 @ np.hstack([np.eye(3), np.zeros((3, 1))])
        P2 = self.K2 @ np.hstack([self.R, self.T.reshape(3, 1)])
        return P1, P2

    def project(self, points_mm, camera: str) -> np.ndarray:
        """World points (N, 3) to distorted pixels (N, 2) in camera ``'left'`` or ``'right'``."""
        pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 1, 3)
        if camera == "left":
            rvec, tvec, K, D = np.zeros(3), np.zeros(3), self.K1, self.D1
        elif camera == "right":
            rvec, tvec, K, D = cv2.Rodrigues(self.R)[0], self.T, self.K2, self.D2
        else:
            raise ValueError(f"camera must be 'left' or 'right', got {camera!r}")
        return cv2.projectPoints(pts, rvec, tvec, K, D)[0].reshape(-1, 2)


#: The focal lengths a calibration may have, px (beyond them it is no camera: an error in the file).
FOCAL_PX = (1.0, 1e6)
#: The shortest baseline a stereo calibration may have, mm.
MIN_BASELINE_MM = 1e-3


def _cv_reason(e: cv2.error) -> str:
    """OpenCV's own words for an error, without its source file and line."""
    msg = " ".join(str(getattr(e, "msg", e)).split())
    return msg.split("error: ", 1)[-1]


def _mat(fs: cv2.FileStorage, path: str, name: str) -> np.ndarray:
    node = fs.getNode(name)
    if node.empty() or node.isNone():
        raise CalibrationError(f"{path}: node '{name}' missing")
    if not node.isMap():
        raise CalibrationError(f"{path}: node '{name}' is not a matrix (an !!opencv-matrix with rows, cols, dt, data)")
    try:
        m = node.mat()
    except cv2.error as e:                 # e.g. a data list of another length than rows x cols
        rows, cols, data = (node.getNode(k) for k in ("rows", "cols", "data"))
        if not (rows.empty() or cols.empty() or data.empty()) and data.size() != rows.real() * cols.real():
            raise CalibrationError(f"{path}: node '{name}' declares {rows.real():g} x {cols.real():g} but its data has "
                                   f"{data.size()} values") from None
        raise CalibrationError(f"{path}: node '{name}' is not a valid matrix (OpenCV: {_cv_reason(e)})") from None
    if m is None:
        raise CalibrationError(f"{path}: node '{name}' is not a matrix")
    m = np.asarray(m, dtype=np.float64)
    if not np.all(np.isfinite(m)):
        raise CalibrationError(f"{path}: node '{name}' has non-finite values")
    return m


def load_calibration(path) -> StereoCalibration:
    """Read ``calibration.yaml``; a missing node or a wrong shape is a :class:`CalibrationError`."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CalibrationError(f"{path}: no such file")
    try:
        fs = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
    except cv2.error as e:
        raise CalibrationError(f"{path}: cannot be parsed by cv2.FileStorage ({e.msg.strip()})") from None
    except SystemError as e:   # some malformed YAML surfaces from OpenCV's binding as this
        detail = " ".join(str(e.__cause__ or e).split())
        raise CalibrationError(f"{path}: cannot be parsed by cv2.FileStorage (not valid YAML: {detail})") from None
    if not fs.isOpened():
        raise CalibrationError(f"{path}: cannot be opened by cv2.FileStorage")
    try:
        size = []
        for name in ("image_width", "image_height"):
            node = fs.getNode(name)
            if node.empty() or not node.isInt() and not node.isReal():
                raise CalibrationError(f"{path}: node '{name}' missing or not a number")
            v = node.real()
            if v != int(v) or v < 1:
                raise CalibrationError(f"{path}: node '{name}' must be a positive integer, got {v}")
            size.append(int(v))
        mats = {n: _mat(fs, path, n) for n in ("K1", "D1", "K2", "D2", "R", "T")}
    finally:
        fs.release()
    for n in ("K1", "K2", "R"):
        if mats[n].shape != (3, 3):
            raise CalibrationError(f"{path}: '{n}' has shape {mats[n].shape}, expected (3, 3)")
    for n in ("D1", "D2"):
        if mats[n].size not in _DIST_SIZES or 1 not in mats[n].shape:
            raise CalibrationError(f"{path}: '{n}' has shape {mats[n].shape}, expected a vector of 4, 5, 8, 12 or 14")
    if mats["T"].size != 3:
        raise CalibrationError(f"{path}: 'T' has shape {mats['T'].shape}, expected 3 values")
    if abs(np.linalg.det(mats["R"]) - 1) > 1e-6 or np.abs(mats["R"] @ mats["R"].T - np.eye(3)).max() > 1e-6:
        raise CalibrationError(f"{path}: 'R' is not a rotation matrix")
    for n in ("K1", "K2"):
        K = mats[n]
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-9 or np.any(K[2, :2] != 0) or K[1, 0] != 0:
            raise CalibrationError(f"{path}: '{n}' is not a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
        lo, hi = FOCAL_PX
        if not (lo <= K[0, 0] <= hi and lo <= K[1, 1] <= hi):
            raise CalibrationError(f"{path}: '{n}' has focal lengths {K[0, 0]:.4g} / {K[1, 1]:.4g} px, outside "
                                   f"{lo:g} .. {hi:g} px: not a camera")
        w, h = size
        if not (-w <= K[0, 2] <= 2 * w and -h <= K[1, 2] <= 2 * h):
            raise CalibrationError(f"{path}: '{n}' has its principal point ({K[0, 2]:.4g}, {K[1, 2]:.4g}) px far outside "
                                   f"the {w} x {h} px image")
    if np.linalg.norm(mats["T"]) < MIN_BASELINE_MM:
        raise CalibrationError(f"{path}: 'T' = {mats['T'].ravel().tolist()}: the cameras are at the same place "
                               f"(a baseline under {MIN_BASELINE_MM:g} mm): no depth can be triangulated")
    return StereoCalibration(mats["K1"], mats["D1"].ravel(), mats["K2"], mats["D2"].ravel(), mats["R"],
                             mats["T"].ravel(), (size[0], size[1]))


def save_calibration(path, cal: StereoCalibration, *, rms_px: float | None = None) -> None:
    """Write ``calibration.yaml`` with all the spec's nodes (and ``E``, ``F``), atomically.

    ``cv2.FileStorage`` writes a temporary ``.yaml`` beside ``path``, which is then renamed
    over it: an interrupted write leaves the previous file intact.
    """
    path = os.fspath(path)
    folder = os.path.dirname(path) or "."
    if not os.path.isdir(folder):
        raise OSError(f"{path}: the folder {folder} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".partial.yaml", dir=folder)
    os.fchmod(fd, output_mode(path))          # the mode every output file has (mkstemp's is owner-only)
    os.close(fd)
    try:
        fs = cv2.FileStorage(tmp, cv2.FILE_STORAGE_WRITE)
        if not fs.isOpened():
            raise OSError(f"{path}: cv2.FileStorage cannot write {tmp}")
        fs.write("image_width", int(cal.image_size[0]))
        fs.write("image_height", int(cal.image_size[1]))
        fs.write("K1", cal.K1)
        fs.write("D1", cal.D1.reshape(1, -1))
        fs.write("K2", cal.K2)
        fs.write("D2", cal.D2.reshape(1, -1))
        fs.write("R", cal.R)
        fs.write("T", cal.T.reshape(3, 1))
        fs.write("E", cal.essential_matrix)
        fs.write("F", cal.fundamental_matrix)
        if rms_px is not None:
            fs.write("rms_px", float(rms_px))
        fs.release()
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, output_mode(path))       # (FileStorage may have written the file anew)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
