"""Stereo calibration from chessboard pairs (the paper's Section IV-B initialisation).

``findChessboardCorners`` and ``cornerSubPix`` in each image of each pair,
``calibrateCamera`` per camera, then ``stereoCalibrate`` with the intrinsics fixed for the
pose of the right camera; RMS reprojection errors are reported.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from formats.calibration import StereoCalibration

__all__ = ["find_board", "board_points", "calibrate_stereo", "CalibrationReport"]

_SUBPIX = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)


def board_points(cols: int, rows: int, square_mm: float) -> np.ndarray:
    """Inner corners ``(i s, j s, 0)`` in OpenCV's order (along a row first), shape (cols rows, 3)."""
    j, i = np.mgrid[0:rows, 0:cols]
    return np.column_stack([i.ravel() * square_mm, j.ravel() * square_mm, np.zeros(i.size)]).astype(np.float32)


def find_board(img: np.ndarray, cols: int, rows: int) -> np.ndarray | None:
    """Sub-pixel inner corners of shape (cols rows, 2), or None when the board is not found."""
    gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    ok, corners = cv2.findChessboardCorners(gray, (cols, rows), flags=cv2.CALIB_CB_ADAPTIVE_THRESH
                                            | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), _SUBPIX)
    return corners.reshape(-1, 2)


@dataclass(frozen=True)
class CalibrationReport:
    """RMS reprojection errors, px, and which pairs were used."""

    rms_left: float
    rms_right: float
    rms_stereo: float
    pairs_used: tuple[str, ...]
    pairs_rejected: tuple[str, ...]


def calibrate_stereo(pairs: list[tuple[Path, Path]], cols: int, rows: int, square_mm: float,
                     image_size: tuple[int, int]) -> tuple[StereoCalibration, CalibrationReport]:
    """Calibrate both cameras and their relative pose from chessboard image pairs.

    A pair whose board is not found in both images is skipped (and reported). At least
    three pairs must remain.
    """
    obj = board_points(cols, rows, square_mm)
    objs, left_pts, right_pts, used, rejected = [], [], [], [], []
    for lp, rp in pairs:
        li, ri = cv2.imread(str(lp), cv2.IMREAD_GRAYSCALE), cv2.imread(str(rp), cv2.IMREAD_GRAYSCALE)
        if li is None or ri is None:
            raise ValueError(f"calibration pair {lp.name}/{rp.name}: unreadable image")
        if (li.shape[1], li.shape[0]) != tuple(image_size) or li.shape != ri.shape:
            raise ValueError(f"calibration pair {lp.name}: images are {li.shape[::-1]} px, recording frames {image_size}")
        cl, cr = find_board(li, cols, rows), find_board(ri, cols, rows)
        if cl is None or cr is None:
            rejected.append(lp.name)
            continue
        objs.append(obj)
        left_pts.append(cl.astype(np.float32))
        right_pts.append(cr.astype(np.float32))
        used.append(lp.name)
    if len(objs) < 3:
        raise ValueError(f"calibration: the {cols}x{rows} board was found in both images of only {len(objs)} "
                         f"of {len(pairs)} pairs; at least 3 are needed")
    # k3 is fixed at 0: with small images and moderate tilts it is not determined and trades
    # off against k2 (values of +-20 were seen), which would extrapolate badly at the corners.
    flags = cv2.CALIB_FIX_K3
    rms1, K1, D1, _, _ = cv2.calibrateCamera(objs, left_pts, image_size, None, None, flags=flags)
    rms2, K2, D2, _, _ = cv2.calibrateCamera(objs, right_pts, image_size, None, None, flags=flags)
    rms, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(
        objs, left_pts, right_pts, K1, D1, K2, D2, image_size, flags=cv2.CALIB_FIX_INTRINSIC,
        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 200, 1e-9))
    cal = StereoCalibration(K1, D1.ravel(), K2, D2.ravel(), R, T.ravel(), tuple(image_size))
    return cal, CalibrationReport(float(rms1), float(rms2), float(rms), tuple(used), tuple(rejected))
