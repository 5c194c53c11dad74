"""Stereo matching and triangulation (Section IV-B).

Matching combines the epipolar constraint (Sampson distance of undistorted points under
the calibration's fundamental matrix) with the relative-position constraint: the pair's
triangulated point must lie in the slab around the rim plane where the membrane can be
(within ``max_deflection_mm`` of the plane, inside the rim), which rules out the wrong
pairs along an epipolar line. Pairs are assigned one-to-one by
``scipy.optimize.linear_sum_assignment`` on the Sampson distance.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from formats import MembraneFrame
from formats.calibration import StereoCalibration

__all__ = ["undistort", "sampson_distance", "triangulate", "match_stereo"]


def undistort(uv: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Distorted pixels (N, 2) to undistorted pixels (N, 2) of the same camera matrix."""
    if len(uv) == 0:
        return np.zeros((0, 2))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
    return cv2.undistortPoints(np.asarray(uv, np.float64).reshape(-1, 1, 2), K, D, None, None, K, crit).reshape(-1, 2)


def sampson_distance(F: np.ndarray, xl: np.ndarray, xr: np.ndarray, *, pairwise: bool = False) -> np.ndarray:
    """Sampson distances (px) under ``F`` of undistorted points ``xl`` (N, 2), ``xr`` (M, 2).

    All pairs, (N, M); or, with ``pairwise``, of corresponding rows (N,) (N = M).
    """
    hl = np.column_stack([xl, np.ones(len(xl))])
    hr = np.column_stack([xr, np.ones(len(xr))])
    Fx = hl @ F.T            # (N, 3): F x_l
    Ftx = hr @ F             # (M, 3): F^T x_r
    if pairwise:
        num = np.einsum("ij,ij->i", hr, Fx)
        return np.abs(num) / np.sqrt(Fx[:, 0] ** 2 + Fx[:, 1] ** 2 + Ftx[:, 0] ** 2 + Ftx[:, 1] ** 2)
    num = hr @ Fx.T          # (M, N): x_r^T F x_l
    den = Fx[:, 0] ** 2 + Fx[:, 1] ** 2 + (Ftx[:, 0] ** 2 + Ftx[:, 1] ** 2)[:, None]
    return (np.abs(num) / np.sqrt(den)).T


def triangulate(cal: StereoCalibration, xl: np.ndarray, xr: np.ndarray) -> np.ndarray:
    """World points (N, 3) of corresponding undistorted pixels (``cv2.triangulatePoints``)."""
    if len(xl) == 0:
        return np.zeros((0, 3))
    P1, P2 = cal.projection_matrices()
    X = cv2.triangulatePoints(P1, P2, np.asarray(xl, np.float64).T, np.asarray(xr, np.float64).T)
    return (X[:3] / X[3]).T


def match_stereo(cal: StereoCalibration, uv_left: np.ndarray, uv_right: np.ndarray, *,
                 frame: MembraneFrame | None = None, max_sampson_px: float = 1.5,
                 max_deflection_mm: float = 30.0, depth_range_mm=(50.0, 2000.0)):
    """One-to-one stereo pairs of two sets of detections.

    Returns
    -------
    pairs : ndarray of int, shape (P, 2)
        Indices (left, right).
    points : ndarray of shape (P, 3)
        Their triangulated world points.
    sampson : ndarray of shape (P,)
    """
    if len(uv_left) == 0 or len(uv_right) == 0:
        return np.zeros((0, 2), int), np.zeros((0, 3)), np.zeros(0)
    xl = undistort(uv_left, cal.K1, cal.D1)
    xr = undistort(uv_right, cal.K2, cal.D2)
    cost = sampson_distance(cal.fundamental_matrix, xl, xr)
    ok = cost <= max_sampson_px
    # relative position: triangulate the epipolar candidates and keep those on the membrane
    ii, jj = np.nonzero(ok)
    if ii.size:
        X = triangulate(cal, xl[ii], xr[jj])
        z = X[:, 2]
        good = (z > depth_range_mm[0]) & (z < depth_range_mm[1])
        if frame is not None:
            xy, u = frame.to_membrane(X)
            good &= (np.abs(u) <= max_deflection_mm) & (np.hypot(xy[:, 0], xy[:, 1]) <= frame.radius_mm)
        ok[ii[~good], jj[~good]] = False
    big = 1e6
    r, c = linear_sum_assignment(np.where(ok, cost, big))
    keep = ok[r, c]
    r, c = r[keep], c[keep]
    return np.column_stack([r, c]), triangulate(cal, xl[r], xr[c]), cost[r, c]
