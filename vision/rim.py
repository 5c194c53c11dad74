"""Membrane initialisation (Section IV-B): the rim of the aperture, in both images and in 3-D.

1. :func:`static_image`: the per-pixel maximum of frames spread over the recording, which
   removes the instruments (they move; the plate and the rim do not).
2. :func:`rim_edge_points`: the aperture's first ellipse from the largest bright region
   (Otsu threshold, ``cv2.fitEllipse`` of its outline), then sub-pixel edge points where
   radial intensity profiles cross half-way between the membrane and the rim's shadow.
3. :func:`fit_rim_circle`: one 3-D circle (centre, normal, radius) whose images fit the
   edge points of both cameras, by ``scipy.optimize.least_squares`` on the first-order
   (Sampson) distance of each undistorted edge point to the image conic of the circle.

The membrane frame then follows the spec (:meth:`vision.geometry.MembraneFrame.from_plane`).
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.optimize import least_squares

from formats import MembraneFrame
from formats.calibration import StereoCalibration

from .stereo import triangulate, undistort

__all__ = ["static_image", "rim_ellipse", "rim_edge_points", "fit_rim_circle", "find_rim"]


def static_image(frames) -> np.ndarray:
    """Per-pixel maximum of a sequence of grayscale frames."""
    out = None
    for f in frames:
        out = f.copy() if out is None else np.maximum(out, f)
    if out is None:
        raise ValueError("static_image needs at least one frame")
    return out


def _ellipse_distance(pts: np.ndarray, ellipse) -> np.ndarray:
    """Approximate distance (px) of points to an OpenCV ellipse."""
    (cu, cv_), (A, B), ang = ellipse
    th = np.deg2rad(ang)
    d = pts - (cu, cv_)
    x = d[:, 0] * np.cos(th) + d[:, 1] * np.sin(th)
    y = -d[:, 0] * np.sin(th) + d[:, 1] * np.cos(th)
    rho = np.sqrt((x / (0.5 * A)) ** 2 + (y / (0.5 * B)) ** 2)
    return np.abs(rho - 1) * 0.25 * (A + B)


def _ransac_ellipse(pts: np.ndarray, *, tol: float = 1.5, iters: int = 300, seed: int = 0):
    """``cv2.fitEllipse`` on the largest consensus set of points (RANSAC on 6-point samples)."""
    rng = np.random.default_rng(seed)
    best, best_in = None, None
    for _ in range(iters):
        sample = pts[rng.choice(len(pts), 6, replace=False)]
        try:
            e = cv2.fitEllipse(sample.astype(np.float32))
        except cv2.error:
            continue
        if not np.all(np.isfinite(e[1])) or min(e[1]) <= 0:
            continue
        inl = _ellipse_distance(pts, e) < tol
        if best_in is None or inl.sum() > best_in.sum():
            best, best_in = e, inl
    if best is None or best_in.sum() < 0.3 * len(pts):
        raise ValueError("rim: no ellipse is consistent with the membrane's outline")
    return cv2.fitEllipse(pts[best_in].astype(np.float32)), best_in


def rim_ellipse(gray: np.ndarray):
    """``((u, v), (A, B), angle)`` of the aperture: a RANSAC ellipse on the outline of the
    largest bright region (parts of the outline along an instrument are outliers)."""
    blur = cv2.GaussianBlur(gray, (0, 0), 2.0)
    _, mask = cv2.threshold(blur, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask)
    if n < 2:
        raise ValueError("rim: no bright membrane region found in the image")
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    region = (labels == biggest).astype(np.uint8)
    contours, _ = cv2.findContours(region, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    c = max(contours, key=len).reshape(-1, 2).astype(np.float64)
    if len(c) < 40:
        raise ValueError("rim: the membrane region is too small")
    return _ransac_ellipse(c)[0]


def rim_edge_points(gray: np.ndarray, n_angles: int = 360, *, band: float = 0.12) -> np.ndarray:
    """Sub-pixel points (N, 2) on the aperture's edge (distorted pixels).

    Along each radial line through the first ellipse's centre, the intensity profile from
    ``1 - band`` to ``1 + band`` of the ellipse is sampled (bilinear, 0.1 px steps); the
    edge is where it first falls through the middle between the inner (membrane) level and
    the darkest (shadow) level beyond it. Profiles with too little contrast are dropped.
    """
    (cu, cv_), (A, B), ang = rim_ellipse(gray)
    img = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), 0.7)
    th = np.deg2rad(ang)
    phi = 2 * np.pi * np.arange(n_angles) / n_angles
    # points on the ellipse (OpenCV's angle rotates the first axis A from the u axis)
    eu = 0.5 * A * np.cos(phi)
    ev = 0.5 * B * np.sin(phi)
    pu = cu + eu * np.cos(th) - ev * np.sin(th)
    pv = cv_ + eu * np.sin(th) + ev * np.cos(th)
    s = np.arange(1 - band, 1 + band, 0.1 / max(A, B) * 2)
    mu = (cu + np.outer(pu - cu, s)).astype(np.float32)
    mv = (cv_ + np.outer(pv - cv_, s)).astype(np.float32)
    prof = cv2.remap(img, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out = []
    for i in range(n_angles):
        p = prof[i]
        inner = np.median(p[: len(p) // 4])
        k_min = int(np.argmin(p))
        low = p[k_min]
        if inner - low < 30:
            continue
        mid = 0.5 * (inner + low)
        below = np.flatnonzero(p[:k_min + 1] < mid)
        if below.size == 0 or below[0] == 0:
            continue
        k = below[0]
        f = (p[k - 1] - mid) / (p[k - 1] - p[k])
        sk = s[k - 1] + f * (s[k] - s[k - 1])
        out.append((cu + (pu[i] - cu) * sk, cv_ + (pv[i] - cv_) * sk))
    out = np.array(out).reshape(-1, 2)
    if len(out):
        out = out[_ellipse_distance(out, ((cu, cv_), (A, B), ang)) < 2.0]
    if len(out) < 20:
        raise ValueError(f"rim: only {len(out)} edge points found")
    return out


def _basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def _conic(K: np.ndarray, R: np.ndarray, t: np.ndarray, c: np.ndarray, n: np.ndarray, r: float) -> np.ndarray:
    """Image conic (3, 3) of the circle (c, n, r) in the undistorted camera K [R | t]."""
    e1, e2 = _basis(n)
    H = K @ (R @ np.column_stack([e1, e2, c]) + np.outer(t, [0.0, 0.0, 1.0]))
    Hi = np.linalg.inv(H)
    return Hi.T @ np.diag([1.0, 1.0, -(r**2)]) @ Hi


def _normal(a: float, b: float) -> np.ndarray:
    return np.array([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), -np.cos(a)])


def fit_rim_circle(cal: StereoCalibration, edge_left: np.ndarray, edge_right: np.ndarray,
                   ellipse_left=None, ellipse_right=None):
    """The 3-D circle (centre (3,), unit normal (3,), radius) fitting both images' edge points.

    Returns also the RMS first-order distance of the edge points to the fitted conics, px.
    """
    xl = undistort(edge_left, cal.K1, cal.D1)
    xr = undistort(edge_right, cal.K2, cal.D2)
    cams = [(cal.K1, np.eye(3), np.zeros(3), xl), (cal.K2, cal.R, cal.T, xr)]
    # start: the triangulated centres of the two edge sets, facing the cameras
    c0 = triangulate(cal, xl.mean(axis=0, keepdims=True), xr.mean(axis=0, keepdims=True))[0]
    f = cal.K1[0, 0]
    r0 = 0.5 * (np.ptp(xl[:, 0]) + np.ptp(xl[:, 1])) / 2 * c0[2] / f

    def residuals(p):
        c, n, r = p[:3], _normal(p[3], p[4]), p[5]
        res = []
        for K, R, t, x in cams:
            C = _conic(K, R, t, c, n, r)
            h = np.column_stack([x, np.ones(len(x))])
            Ch = h @ C.T
            alg = np.einsum("ij,ij->i", h, Ch)
            grad = 2 * np.hypot(Ch[:, 0], Ch[:, 1])
            res.append(alg / np.maximum(grad, 1e-12))
        return np.concatenate(res)

    p0 = np.concatenate([c0, [0.05, 0.0, r0]])
    scale = np.array([10, 10, 10, 0.1, 1.0, 10])
    sol = least_squares(residuals, p0, x_scale=scale, loss="soft_l1", f_scale=0.5)
    # refit on the inliers of the robust fit, in plain least squares
    res = residuals(sol.x)
    keep = np.abs(res) < 1.0
    n_l = len(xl)
    cams = [(cal.K1, np.eye(3), np.zeros(3), xl[keep[:n_l]]), (cal.K2, cal.R, cal.T, xr[keep[n_l:]])]
    sol = least_squares(residuals, sol.x, x_scale=scale)
    c, n, r = sol.x[:3], _normal(sol.x[3], sol.x[4]), float(sol.x[5])
    rms = float(np.sqrt(np.mean(residuals(sol.x) ** 2)))
    return c, n, abs(r), rms


def find_rim(cal: StereoCalibration, left_frames, right_frames) -> tuple[MembraneFrame, dict]:
    """The membrane frame from the rim seen in several frames of both cameras."""
    sl, sr = static_image(left_frames), static_image(right_frames)
    el, er = rim_edge_points(sl), rim_edge_points(sr)
    c, n, r, rms = fit_rim_circle(cal, el, er)
    frame = MembraneFrame.from_plane(c, n, r)
    return frame, {"rms_px": rms, "n_edge_left": len(el), "n_edge_right": len(er)}
