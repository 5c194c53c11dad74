"""Marker extraction (Section IV-B): Canny edges and ellipse fitting, and a windowed tracker.

Two detectors return the same :class:`Detections`:

:func:`detect_markers`
    The paper's method, on the whole image (or a region): ``cv2.Canny`` edges, contours,
    an OpenCV ellipse fit (``cv2.fitEllipseDirect``, Fitzgibbon's direct least squares,
    which always returns an ellipse and is 3x faster than ``cv2.fitEllipse``), filtered by size, axis ratio, how well the contour follows the
    ellipse, and contrast (dark inside, bright around). Used to initialise and to
    re-acquire.
:func:`measure_in_windows`
    For steady-state tracking: a window around each predicted marker position (the
    paper's "search areas"), the dark blob's centre and shape from image moments, checked
    against the expected marker size and a bright surround. All windows at once.

Both refine the centre to sub-pixel precision as the dark-weighted centroid
``sum w (u, v) / sum w`` with ``w = max(background - I - tau, 0)`` inside the marker's
ellipse grown by 1.5 px, where the background is the image's morphological closing (the
markers removed). For a 5 mm circle at 300 mm the centre of the projected ellipse and the
projection of the circle's centre differ by ``f r^2 sin(2 theta) / (4 Z^2)`` (theta the
tilt), below 0.01 px here, so the centroid is taken as the projected centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from .surround import cut_fraction, surround_arc
from .windows import HAVE_NUMBA, window_moments, window_shapes

__all__ = ["MarkerParams", "Detections", "detect_markers", "measure_in_windows", "background", "print_style"]


@dataclass(frozen=True)
class MarkerParams:
    """Expected marker appearance and detector thresholds.

    Attributes
    ----------
    diameter_px : float
        Expected marker diameter in the image, px (from the marker size and distance).
    size_tolerance : float
        Accepted ratio of a detection's mean diameter to ``diameter_px`` (1/t .. t).
    min_axis_ratio : float
        Minor / major axis of the fitted ellipse.
    min_contrast : float
        Background minus marker intensity, gray levels.
    canny_low, canny_high : float
        Canny thresholds.
    max_fit_residual_px : float
        RMS distance of the contour points from the fitted ellipse.
    ring_inner : float
        The print: 0 for filled discs, else printed rings whose inner radius is this fraction
        of the outer one (:func:`print_style` estimates it from an image). A ring's centre is
        not dark, and its dark blob's second moments are those of an annulus.
    """

    diameter_px: float = 11.0
    size_tolerance: float = 1.45
    min_axis_ratio: float = 0.6
    min_contrast: float = 40.0
    canny_low: float = 40.0
    canny_high: float = 110.0
    max_fit_residual_px: float = 0.6
    ring_inner: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.ring_inner < 0.95:
            raise ValueError(f"ring_inner must be in [0, 0.95), got {self.ring_inner!r}")
        if not self.diameter_px > 2:
            raise ValueError(f"diameter_px must be > 2 px, got {self.diameter_px!r}")
        if not self.size_tolerance > 1:
            raise ValueError(f"size_tolerance must be > 1, got {self.size_tolerance!r}")


@dataclass(frozen=True, eq=False)
class Detections:
    """Markers found in one image.

    Attributes
    ----------
    uv : ndarray of shape (N, 2)
        Sub-pixel centres (u, v), px, distorted image coordinates.
    axes : ndarray of shape (N, 2)
        Full major and minor axis lengths, px.
    angle : ndarray of shape (N,)
        Ellipse orientation, degrees (OpenCV's convention).
    contrast : ndarray of shape (N,)
        Background minus the darkest marker intensities, gray levels.
    """

    uv: np.ndarray
    axes: np.ndarray
    angle: np.ndarray
    contrast: np.ndarray

    def __len__(self) -> int:
        return self.uv.shape[0]

    @classmethod
    def empty(cls) -> "Detections":
        return cls(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0))


def background(gray: np.ndarray, diameter_px: float) -> np.ndarray:
    """The image without the markers: a morphological closing wider than a marker, float32."""
    k = int(np.ceil(1.6 * diameter_px)) | 1
    return cv2.morphologyEx(gray, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))).astype(np.float32)


def surround_radius(diameter_px, support_px: float | None):
    """The radius the surround check protects (px): the marker's edge (``support_px`` None), or
    the disc its centre is measured from, ``0.53 d + support_px`` (see :func:`measure_in_windows`)."""
    return 0.5 * diameter_px if support_px is None else 0.53 * diameter_px + support_px


def _refine(gray_f: np.ndarray, bg: np.ndarray, uv: np.ndarray, axes: np.ndarray, angle: np.ndarray):
    """Dark-weighted centroids inside each grown ellipse, all at once; returns (uv, contrast, ok)."""
    H, W = gray_f.shape
    n = len(uv)
    half = int(np.ceil(0.5 * axes.max() + 2.0)) if n else 0
    ci = np.rint(uv).astype(int)
    ok = (ci[:, 0] >= half) & (ci[:, 1] >= half) & (ci[:, 0] < W - half) & (ci[:, 1] < H - half)
    out, contrast = uv.copy(), np.zeros(n)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return out, contrast, ok
    off = np.arange(-half, half + 1)
    rows = ci[idx, 1][:, None, None] + off[None, :, None]
    cols = ci[idx, 0][:, None, None] + off[None, None, :]
    diff = bg[rows, cols] - gray_f[rows, cols]
    c = diff.reshape(idx.size, -1).max(axis=1)
    du = cols - uv[idx, 0][:, None, None]
    dv = rows - uv[idx, 1][:, None, None]
    th = np.deg2rad(angle[idx])[:, None, None]
    a_ = (0.5 * axes[idx, 0] + 1.5)[:, None, None]
    b_ = (0.5 * axes[idx, 1] + 1.5)[:, None, None]
    inside = ((du * np.cos(th) + dv * np.sin(th)) / a_) ** 2 + ((-du * np.sin(th) + dv * np.cos(th)) / b_) ** 2 <= 1
    w = np.where(inside, np.clip(diff - 0.25 * c[:, None, None], 0, None), 0.0)
    s = w.sum(axis=(1, 2))
    good = s > 0
    s = np.where(good, s, 1)
    out[idx, 0] = (w * cols).sum(axis=(1, 2)) / s
    out[idx, 1] = (w * rows).sum(axis=(1, 2)) / s
    contrast[idx] = c
    ok[idx] &= good
    return out, contrast, ok


def _ellipse(c, d, t, params, residual):
    """``(u, v, A, B, angle)`` of ``cv2.fitEllipseDirect`` of a contour, or None when it is not a
    marker-like ellipse (size within ``d / t .. d t``, axis ratio, RMS fit residual)."""
    if not np.pi * d / t * 0.7 <= len(c) <= np.pi * d * t * 2.2:
        return None
    (cu, cv_), (A, B), ang = cv2.fitEllipseDirect(c)
    major, minor = max(A, B), min(A, B)
    if minor <= 0 or minor / major < params.min_axis_ratio or not d / t <= 0.5 * (A + B) <= d * t:
        return None
    # RMS distance of the contour from the ellipse (radial, in the ellipse's frame)
    th = math.radians(ang)
    ct, st = math.cos(th), math.sin(th)
    p = c.reshape(-1, 2) - np.array([cu, cv_])
    rho = np.hypot(p @ np.array([2 * ct / A, 2 * st / A]), p @ np.array([-2 * st / B, 2 * ct / B]))
    rho -= 1.0
    if math.sqrt(float(rho @ rho) / rho.size) * 0.25 * (A + B) > residual:
        return None
    return (cu, cv_, A, B, ang)


def _dark_fraction(gray_f, bg, center, radius, contrast) -> float:
    """Fraction of the pixels within ``radius`` of ``center`` that are marker-dark."""
    H, W = gray_f.shape
    r = int(np.ceil(radius))
    cu, cv_ = int(round(center[0])), int(round(center[1]))
    if cu - r < 0 or cv_ - r < 0 or cu + r >= W or cv_ + r >= H:
        return 0.0
    yy, xx = np.mgrid[cv_ - r:cv_ + r + 1, cu - r:cu + r + 1]
    disc = (xx - center[0]) ** 2 + (yy - center[1]) ** 2 <= radius**2
    dark = (bg[cv_ - r:cv_ + r + 1, cu - r:cu + r + 1] - gray_f[cv_ - r:cv_ + r + 1, cu - r:cu + r + 1]) > 0.5 * contrast
    return float(dark[disc].mean()) if disc.any() else 0.0


def detect_markers(gray: np.ndarray, params: MarkerParams = MarkerParams(), *, region=None,
                   bg: np.ndarray | None = None) -> Detections:
    """The paper's detector: Canny, contours, ``cv2.fitEllipse`` and filters, sub-pixel centres.

    Contours are the outer boundaries of the connected edge components (``RETR_CCOMP``,
    top level): a clean marker's edge ring is a component of its own. A marker whose ring
    touches other edges (an instrument's silhouette beside it, or over part of it) merges
    into a larger, non-elliptic component; the holes of such a component are considered
    under stricter size and fit tests (a marker cut by an instrument leaves a hole too,
    and only a clean ellipse of the expected size is taken).

    Parameters
    ----------
    gray : ndarray of uint8, shape (H, W)
    params : MarkerParams
    region : (x0, y0, x1, y1), optional
        Only look inside this pixel rectangle (the paper's search area).
    bg : ndarray, optional
        Precomputed :func:`background`.
    """
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError(f"detect_markers needs an 8-bit grayscale image, got {gray.dtype} {gray.shape}")
    H, W = gray.shape
    x0, y0, x1, y1 = (0, 0, W, H) if region is None else region
    x0, y0, x1, y1 = max(int(x0), 0), max(int(y0), 0), min(int(x1), W), min(int(y1), H)
    if x1 - x0 < 4 or y1 - y0 < 4:
        return Detections.empty()
    edges = cv2.Canny(gray[y0:y1, x0:x1], params.canny_low, params.canny_high, L2gradient=True)
    contours, hierarchy = cv2.findContours(edges, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hierarchy is None:
        return Detections.empty()
    d, t = params.diameter_px, params.size_tolerance
    cand, merged = [], set()
    for i, h in enumerate(hierarchy[0]):
        if h[3] < 0:
            fit = _ellipse(contours[i], d, t, params, params.max_fit_residual_px)
            if fit is None:
                merged.add(i)
            else:
                cand.append(fit)
    n_clean = len(cand)
    for i, h in enumerate(hierarchy[0]):
        if h[3] in merged:
            fit = _ellipse(contours[i], d, min(t, 1.12), params, 0.5 * params.max_fit_residual_px)
            if fit is not None:
                cand.append(fit)
    if not cand:
        return Detections.empty()
    cand = np.array(cand)
    cand[:, :2] += (x0, y0)
    if bg is None:
        bg = background(gray, d)
    gray_f = gray.astype(np.float32)
    uv, contrast, ok = _refine(gray_f, bg, cand[:, :2], cand[:, 2:4], cand[:, 4])
    ok &= contrast >= params.min_contrast
    if len(cand) > n_clean:
        # A hole of a merged component is a marker only if the disc a whole marker would
        # cover there (the median size of this image's clean markers, 1 px inside its edge)
        # is dark: an instrument lying over part of the marker is brighter than the marker.
        ref = float(np.median(0.5 * (cand[:n_clean, 2] + cand[:n_clean, 3]))) if n_clean >= 3 else d
        for j in range(n_clean, len(cand)):
            if ok[j]:
                ok[j] = _dark_fraction(gray_f, bg, uv[j], 0.5 * ref - 1.0, contrast[j]) >= 0.95
    # a filled marker is dark in the middle: the centre pixel is well below the background
    if params.ring_inner == 0.0:
        ui, vi = np.clip(np.rint(uv[:, 0]).astype(int), 0, W - 1), np.clip(np.rint(uv[:, 1]).astype(int), 0, H - 1)
        ok &= bg[vi, ui] - gray[vi, ui] > 0.5 * contrast
    return Detections(uv[ok], cand[ok, 2:4], cand[ok, 4], contrast[ok])


def measure_in_windows(gray: np.ndarray, centers: np.ndarray, half: int, params: MarkerParams = MarkerParams(),
                       *, bg: np.ndarray | None = None, expected_diameter: np.ndarray | None = None,
                       expected_ratio: np.ndarray | None = None, radius: np.ndarray | None = None,
                       diameter_range=(0.85, 1.10), min_ratio_fraction: float = 0.88,
                       surround_check: bool = False, surround_offset_px: float = 2.0, surround_level: float = 0.25,
                       surround_support_px: float | None = None):
    """Measure one marker in each square window around predicted centres (all at once).

    In each window ``[c - half, c + half]``, within the disc ``radius`` around the predicted
    centre (the marker's radius plus the prediction's spread: what lies beyond, an
    instrument or a neighbour, is ignored), the dark part ``w = max(bg - I - 0.25 c, 0)``
    (``c`` the disc's contrast) gives, by image moments, the centre and the second moments
    of the blob, hence its equivalent diameter ``2 (sqrt(l1) + sqrt(l2))`` and axis ratio
    ``sqrt(l2 / l1)``. A window is accepted when its contrast is high enough, its blob has
    the expected size and foreshortening (a marker partly hidden by an instrument is
    smaller or flatter, and its centroid would be biased) and the blob is compact.

    Parameters
    ----------
    centers : ndarray of shape (K, 2)
        Predicted marker centres, px.
    half : int
        Half the window size, px.
    expected_diameter, expected_ratio : ndarray of shape (K,), optional
        The projected marker's diameter (px) and minor/major axis ratio; default
        ``params.diameter_px`` and no foreshortening check beyond ``params.min_axis_ratio``.
    radius : ndarray of shape (K,), optional
        Radius of the disc searched in each window, px (default: the whole window).
    diameter_range : (low, high)
        Accepted ratio of the moment diameter to the expected one. The clipped weight
        profile of a blurred disc gives about 0.96 of the true diameter (measured on
        simulator images: 0.90 .. 1.05 for wholly visible markers, wider with blur and small
        markers). The range was (0.88, 1.06) before the surround check existed, when it was the
        main guard against cut markers; (0.85, 1.10) keeps 1.1 % more of the visible markers in
        the blurred variant and measures no more hidden ones (benchmarks/robustness.py).
    min_ratio_fraction : float
        Smallest accepted axis ratio as a fraction of the expected one.
    surround_check : bool
        Also refuse a marker that something may cut: on the circle ``surround_offset_px``
        beyond its expected edge, more than :func:`cut_fraction` of the ring is foreign
        (:func:`surround_arc`): an instrument's edge or the rim's wall crosses the marker.
    surround_offset_px : float
        How far beyond the marker's expected edge the ring lies (beyond the edge's blur).
    surround_level : float
        A ring sample is foreign when it differs from the ring's median by more than this
        fraction of the marker's contrast.
    surround_support_px : float, optional
        What the surround check protects: None, the marker's expected edge (radius
        ``d / 2``); else the disc whose dark pixels the centre is taken from, the search
        disc's own terms without the prediction's spread: radius ``0.53 d`` (the accepted
        size range) plus this edge blur, px. The ring then lies ``surround_offset_px`` beyond
        that disc, and an edge reaching into it refuses the marker: something dark inside the
        disc but off the marker (an instrument's edge, its shadow) pulls the centre towards it
        as much as a cut does.

    Returns
    -------
    uv : ndarray of shape (K, 2)
        Measured centres (NaN where not accepted).
    ok : ndarray of bool, shape (K,)
    """
    K = centers.shape[0]
    uv = np.full((K, 2), np.nan)
    ok = np.zeros(K, bool)
    if K == 0:
        return uv, ok
    if bg is None:
        bg = background(gray, params.diameter_px)
    exp_d = np.full(K, params.diameter_px) if expected_diameter is None else np.asarray(expected_diameter, float)
    if HAVE_NUMBA:
        idx, ci, c, m = window_moments(gray, bg, centers, half, radius)
    else:
        idx, ci, diff = _window_darkness(gray, bg, centers, half, radius)
        c, m = _blob_moments(diff, half) if idx.size else (None, None)
    if idx.size == 0:
        return uv, ok
    # an annulus of radii (rho R, R) has second moments (R^2 + rho^2 R^2) / 4: its moment diameter is
    # sqrt(1 + rho^2) times a disc's
    exp_m = exp_d[idx] * math.sqrt(1.0 + params.ring_inner ** 2)
    min_ratio = np.full(idx.size, params.min_axis_ratio) if expected_ratio is None else \
        min_ratio_fraction * np.asarray(expected_ratio, float)[idx]
    shapes = window_shapes if HAVE_NUMBA else blob_shapes
    mu, mv, good = shapes(m, c, exp_m, min_ratio, float(params.min_contrast), float(diameter_range[0]),
                          float(diameter_range[1]))
    if surround_check and good.any():
        g = np.flatnonzero(good)
        centre = ci[idx[g]] + np.column_stack([mu[g], mv[g]])
        R = surround_radius(exp_d[idx[g]], surround_support_px)
        arc = surround_arc(gray, centre, R + surround_offset_px, c[g], level=surround_level)
        good[g[arc > cut_fraction(R, R + surround_offset_px)]] = False
    sel = idx[good]
    uv[sel, 0] = ci[sel, 0] + mu[good]
    uv[sel, 1] = ci[sel, 1] + mv[good]
    ok[sel] = True
    return uv, ok


def print_style(gray: np.ndarray, params: MarkerParams) -> float:
    """The markers' print in an image: 0.0 for filled discs, else the inner radius of printed
    rings as a fraction of the outer one. Markers are detected without the dark-centre test,
    and the dark fraction ``f`` of each one's disc (within 1 px of its edge) is measured: a
    disc gives about 1, a ring with inner radius ``rho R`` gives ``1 - (rho R / (R - 1))^2``."""
    probe = replace(params, ring_inner=0.5)
    d = detect_markers(gray, probe)
    if len(d) < 3:
        return 0.0
    bg = background(gray, params.diameter_px)
    gray_f = gray.astype(np.float32)
    R = 0.25 * (d.axes[:, 0] + d.axes[:, 1])
    f = np.array([_dark_fraction(gray_f, bg, uv, r - 1.0, c) for uv, r, c in zip(d.uv, R, d.contrast)])
    f_med = float(np.median(f))
    if f_med > 0.85:
        return 0.0
    r_med = float(np.median(R))
    return float(np.clip(math.sqrt(max(1.0 - f_med, 0.0)) * (r_med - 1.0) / r_med, 0.05, 0.9))


def _window_darkness(gray: np.ndarray, bg: np.ndarray, centers: np.ndarray, half: int, radius):
    """Darkness ``bg - I`` in the square windows around the centres that fit in the image,
    zero outside each window's search disc.

    Returns ``(idx, ci, diff)``: the indices of the windows inside the image, all rounded
    centres (K, 2) and the darkness (len(idx), (2 half + 1)**2) float32, row by row.
    """
    H, W = gray.shape
    gray = gray.astype(np.float32)
    ci = np.rint(np.nan_to_num(centers, nan=-1e6)).astype(int)
    inside = (ci[:, 0] >= half) & (ci[:, 1] >= half) & (ci[:, 0] < W - half) & (ci[:, 1] < H - half)
    idx = np.flatnonzero(inside)
    if idx.size == 0:
        return idx, ci, np.zeros((0, (2 * half + 1) ** 2), np.float32)
    ox, oy = _window_offsets(half)
    flat = (ci[idx, 1][:, None] + oy.astype(int)[None]) * W + (ci[idx, 0][:, None] + ox.astype(int)[None])
    diff = bg.ravel()[flat] - gray.ravel()[flat]
    rad = np.full(idx.size, float(half)) if radius is None else np.minimum(np.asarray(radius, float)[idx], half)
    frac = (centers[idx] - ci[idx]).astype(np.float32)                 # the prediction within its pixel
    d2 = (ox[None] - frac[:, :1]) ** 2 + (oy[None] - frac[:, 1:]) ** 2
    diff[d2 > (rad.astype(np.float32) ** 2)[:, None]] = 0.0
    return idx, ci, diff


def blob_shapes(m, c, exp_m, min_ratio, min_contrast: float, low: float, high: float):
    """The blobs' centres ``(mu, mv)`` (offsets from the window's centre pixel) and which are
    accepted, from the raw moments ``m`` (K, 7) and contrasts ``c`` (K,) of :func:`_blob_moments`:
    contrast at least ``min_contrast``; moment diameter ``2 (sqrt(l1) + sqrt(l2))`` (a uniform
    disc of diameter D has second moments D^2 / 16 along every axis) within ``low .. high``
    times the expected ``exp_m``; axis ratio ``sqrt(l2 / l1)`` at least ``min_ratio``; compact
    (a dark area of about one disc). :func:`vision.windows.window_shapes` is its compiled twin."""
    s = m[:, 0]
    s_safe = np.where(s > 0, s, 1)
    mu, mv = m[:, 1] / s_safe, m[:, 2] / s_safe
    cuu = m[:, 3] / s_safe - mu * mu
    cvv = m[:, 4] / s_safe - mv * mv
    cuv = m[:, 5] / s_safe - mu * mv
    tr, det = cuu + cvv, cuu * cvv - cuv * cuv
    disc = np.sqrt(np.maximum(tr * tr / 4 - det, 0))
    l1, l2 = np.maximum(tr / 2 + disc, 1e-9), np.maximum(tr / 2 - disc, 1e-9)
    dmean = 2 * (np.sqrt(l1) + np.sqrt(l2))
    ratio = np.sqrt(l2 / l1)
    good = (c >= min_contrast) & (s > 0)
    good &= (dmean >= low * exp_m) & (dmean <= high * exp_m)
    good &= ratio >= min_ratio
    good &= m[:, 6] <= 1.6 * np.pi * (dmean / 2 + 1.0) ** 2
    return mu, mv, good


def _window_offsets(half: int) -> tuple[np.ndarray, np.ndarray]:
    off = np.arange(-half, half + 1, dtype=np.float32)
    n = off.size
    return np.tile(off, n), np.repeat(off, n)


def _blob_moments(diff: np.ndarray, half: int) -> tuple[np.ndarray, np.ndarray]:
    """Contrast ``c`` (K,) of each window and the raw moments of its dark blob
    ``w = max(diff - 0.25 c, 0)``: columns ``(sum w, sum w x, sum w y, sum w x^2, sum w y^2,
    sum w x y, count of w > 0)``, as matrix products (K, 7)."""
    c = diff.max(axis=1)
    w = diff - 0.25 * c[:, None]
    np.maximum(w, 0, out=w)
    ox, oy = _window_offsets(half)
    basis = np.stack([np.ones_like(ox), ox, oy, ox * ox, oy * oy, ox * oy], axis=1)   # (n*n, 6)
    m = (w @ basis).astype(np.float64)
    return c, np.column_stack([m, (w > 0).sum(axis=1)])
