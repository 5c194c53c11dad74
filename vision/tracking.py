"""Model-guided marker tracking (Sections IV-C and V): identities across frames.

Each marker keeps its identity by its place on the membrane. Markers move (in the model)
only along the membrane normal, so a marker is its rest position ``(x, y)`` in the membrane
frame (:class:`MarkerMap`) plus a deflection. Per frame (:meth:`StereoTracker.track`):

1. Each marker's predicted deflection (from the estimator, or, without one, its own last
   measurement) and its standard deviation give a predicted 3-D position and, projected
   into both images, a predicted centre with a pixel covariance ``J J^T s_u^2 + s_0^2 I``
   (``J`` the image motion per mm of deflection).
2. Markers with a confident prediction are measured in a search window around it in each
   image (:func:`vision.markers.measure_in_windows`); the measured centre must pass a
   chi-square gate on that covariance, and the left/right pair the epipolar check.
3. The other markers (no prediction yet, or lost for long) are looked for by the full
   detector (:func:`vision.markers.detect_markers`), stereo-matched, triangulated and
   assigned to markers by their in-plane position (and, when a prediction exists, gated
   by it).

Vision never imports the estimator: predictions arrive as plain arrays.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.special import chdtri

from formats import MembraneFrame
from formats.calibration import StereoCalibration

from .markers import MarkerParams, background, detect_markers, measure_in_windows, print_style, surround_radius
from .prediction import prediction_or_coast
from .rim import find_rim
from .stereo import match_stereo, sampson_distance, triangulate, undistort
from .surround import cut_fraction, surround_arc

__all__ = ["TrackerParams", "MarkerMap", "FrameTracks", "StereoTracker", "build_marker_map", "marker_params_for",
           "detect_and_triangulate", "initialise", "track_recording"]


@dataclass(frozen=True)
class TrackerParams:
    """Tracking settings (units px, mm, s).

    Attributes
    ----------
    marker : MarkerParams
    max_window_half_px : int
        Largest search window half-size; markers needing more go to the full detector.
    gate_probability : float
        Chi-square (2 dof) gate of a measured centre against its prediction.
    pixel_floor_px : float
        Standard deviation added to every predicted centre (detection noise, lateral motion).
    max_sampson_px : float
        Epipolar check of a left/right pair.
    inplane_gate_mm : float
        Largest in-plane distance of a full detection from its marker's rest position.
    max_deflection_mm : float
        The slab around the rim plane where the membrane can be (relative-position constraint).
    coast_growth_mm_per_s : float
        Without an estimator: growth of a marker's deflection uncertainty while unseen.
    surround_check : bool
        Refuse a marker that something may cut, in either image: more of the ring
        ``surround_offset_px`` beyond its expected edge is foreign (:func:`vision.surround.surround_arc`)
        than a straight edge through the marker's edge would cover. False: no such check.
    surround_offset_px : float
        Where that ring lies beyond the disc it protects, px (1.5 against 2.0 before version 0.3).
    surround_level : float
        What counts as foreign on that ring: a difference from its median beyond this fraction
        of the marker's contrast. :func:`initialise` raises it for a rig whose membrane around
        the markers is textured or unevenly lit (:func:`calibrate_surround`).
    surround_support_px : float or None
        The check protects the disc the centre is measured from: radius ``0.53 d`` plus this
        edge blur (the search disc without the prediction's spread); something dark reaching
        into it pulls the centre (:func:`vision.markers.measure_in_windows`). None: the
        marker's own edge (the previous rule).
    """

    marker: MarkerParams = MarkerParams()
    max_window_half_px: int = 13
    gate_probability: float = 0.9999
    pixel_floor_px: float = 0.7
    max_sampson_px: float = 1.5
    inplane_gate_mm: float = 3.0
    max_deflection_mm: float = 30.0
    coast_growth_mm_per_s: float = 60.0
    surround_check: bool = True
    surround_offset_px: float = 1.5
    surround_level: float = 0.25
    surround_support_px: float | None = 1.5

    def protected_radius_px(self) -> float:
        """The radius the surround check protects around a full detection, px (as in the windows)."""
        return surround_radius(self.marker.diameter_px, self.surround_support_px)


@dataclass(frozen=True, eq=False)
class MarkerMap:
    """The tracked markers: rest positions in the membrane frame, in a fixed order.

    Attributes
    ----------
    xy_mm : ndarray of shape (M, 2)
    seen : ndarray of int, shape (M,)
        In how many initialisation frames each marker was found.
    """

    xy_mm: np.ndarray
    seen: np.ndarray

    def __len__(self) -> int:
        return self.xy_mm.shape[0]


@dataclass(frozen=True, eq=False)
class FrameTracks:
    """What tracking one stereo frame produced, per marker (M,).

    ``position_mm`` (M, 3) is NaN where not measured; ``uv_left``/``uv_right`` (M, 2) the
    measured centres; ``predicted_left``/``predicted_right`` (M, 2) the predicted centres and
    ``window_half`` (M,) the search windows (0 where the full detector was used);
    ``source`` (M,) is 0 (not measured), 1 (window) or 2 (full detection); ``rejected`` (M,)
    marks measurements refused by the gate or the epipolar check.
    """

    position_mm: np.ndarray
    uv_left: np.ndarray
    uv_right: np.ndarray
    predicted_left: np.ndarray
    predicted_right: np.ndarray
    window_half: np.ndarray
    source: np.ndarray
    rejected: np.ndarray

    @property
    def measured(self) -> np.ndarray:
        return self.source > 0


def marker_params_for(cal: StereoCalibration, frame: MembraneFrame, marker_diameter_mm: float) -> MarkerParams:
    """Marker detector settings for the expected image size of the markers."""
    f = 0.5 * (cal.K1[0, 0] + cal.K1[1, 1] + cal.K2[0, 0] + cal.K2[1, 1]) / 2
    dist = 0.5 * (np.linalg.norm(frame.center_mm) + np.linalg.norm(frame.center_mm - cal.right_center))
    return MarkerParams(diameter_px=float(f * marker_diameter_mm / dist))


def build_marker_map(cal: StereoCalibration, frame: MembraneFrame, frames, params: TrackerParams, *,
                     cluster_mm: float = 2.5, min_fraction: float = 0.05) -> MarkerMap:
    """Markers from several initialisation frames: full detection, stereo matching,
    triangulation, and clustering of the in-plane positions (markers move along the normal,
    so a marker seen in any frame lands at its rest position). A marker must be found in at
    least ``min_fraction`` of the frames. Ordered row by row (y descending, then x)."""
    pts = []
    n = 0
    for left, right in frames:
        n += 1
        X = detect_and_triangulate(cal, frame, left, right, params)[0]
        if len(X):
            pts.append(frame.to_membrane(X)[0])
    if not pts:
        raise ValueError("marker initialisation: no markers were found in the initialisation frames (the detector "
                         "expects dark filled discs of about the recording's marker_diameter_mm on a brighter "
                         "membrane; printed rings or light markers on a dark membrane are not supported)")
    allxy = np.vstack(pts)
    centres, counts = [], []
    for p in allxy:
        if centres:
            d = np.hypot(*(np.array(centres) - p).T)
            j = int(np.argmin(d))
            if d[j] < cluster_mm:
                counts[j] += 1
                centres[j] = centres[j] + (p - centres[j]) / counts[j]
                continue
        centres.append(p.copy())
        counts.append(1)
    centres, counts = np.array(centres), np.array(counts)
    keep = counts >= max(2, min_fraction * n)
    centres, counts = centres[keep], counts[keep]
    order = np.lexsort((centres[:, 0], -np.round(centres[:, 1] / 6.0)))
    return MarkerMap(centres[order], counts[order])


def detect_and_triangulate(cal: StereoCalibration, frame: MembraneFrame, left: np.ndarray, right: np.ndarray,
                           params: TrackerParams, bg_left=None, bg_right=None):
    """Full-image detection in both images, stereo matching and triangulation.

    Returns ``(X (P, 3) world points, uv_left (P, 2), uv_right (P, 2))`` of the matched pairs.
    """
    dl = detect_markers(left, params.marker, bg=bg_left)
    dr = detect_markers(right, params.marker, bg=bg_right)
    pairs, X, _ = match_stereo(cal, dl.uv, dr.uv, frame=frame, max_sampson_px=params.max_sampson_px,
                               max_deflection_mm=params.max_deflection_mm)
    return X, dl.uv[pairs[:, 0]], dr.uv[pairs[:, 1]]


class StereoTracker:
    """Tracks the markers of a :class:`MarkerMap` through stereo frames.

    Parameters
    ----------
    cal : StereoCalibration
    frame : MembraneFrame
    markers : MarkerMap
    params : TrackerParams
    """

    def __init__(self, cal: StereoCalibration, frame: MembraneFrame, markers: MarkerMap,
                 params: TrackerParams = TrackerParams(), *, marker_diameter_mm: float = 5.0):
        self.cal, self.frame, self.markers, self.params = cal, frame, markers, params
        self.marker_diameter_mm = float(marker_diameter_mm)
        self._rvec2 = cv2.Rodrigues(cal.R)[0]
        self._gate = float(chdtri(2, 1.0 - params.gate_probability))   # chi2(2) quantile
        n_markers = len(markers)
        self._last_u = np.full(n_markers, np.nan)
        self._last_t = np.full(n_markers, -np.inf)

    def _project(self, X: np.ndarray):
        pl = cv2.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.cal.K1, self.cal.D1)[0]
        pr = cv2.projectPoints(X.reshape(-1, 1, 3), self._rvec2, self.cal.T, self.cal.K2, self.cal.D2)[0]
        return pl.reshape(-1, 2), pr.reshape(-1, 2)

    def predict_pixels(self, u: np.ndarray, std: np.ndarray):
        """Predicted centres, covariances and marker shapes in both images.

        Returns, per camera, ``(uv (M, 2), cov (M, 2, 2), diameter (M,), axis_ratio (M,))``:
        the projection of each marker's predicted centre, ``J J^T std^2 + s_0^2 I``, and the
        size and foreshortening of its projected circle.
        """
        xy = self.markers.xy_mm
        X = self.frame.to_world(xy, u)
        d = 0.5
        lp, rp = self._project(np.vstack([X, X + d * self.frame.normal]))
        n = len(xy)
        out = []
        for p, (K, R, center) in zip((lp, rp), ((self.cal.K1, np.eye(3), np.zeros(3)),
                                                (self.cal.K2, self.cal.R, self.cal.right_center))):
            J = (p[n:] - p[:n]) / d
            cov = J[:, :, None] * J[:, None, :] * (std**2)[:, None, None]
            cov += self.params.pixel_floor_px**2 * np.eye(2)
            ray = X - center
            depth = ray @ R[2]
            diameter = 0.5 * (K[0, 0] + K[1, 1]) * self.marker_diameter_mm / depth
            ratio = np.abs((ray / np.linalg.norm(ray, axis=1, keepdims=True)) @ self.frame.normal)
            out.append((p[:n], cov, diameter, ratio))
        return out

    def _prediction(self, t: float, predicted_u, predicted_std) -> tuple[np.ndarray, np.ndarray]:
        """Predicted deflection and its standard deviation per marker (inf where unknown)."""
        return prediction_or_coast(t, predicted_u, predicted_std, self._last_u, self._last_t, 0.3,
                                   self.params.coast_growth_mm_per_s)

    def _measure_windows(self, left, right, idx, pred, bg, out: dict) -> None:
        """Step 2: measure markers ``idx`` in their search windows, gate, check epipolar, triangulate."""
        p = self.params
        (pl, cl, dl_exp, rl_exp, disc_l), (pr, cr, dr_exp, rr_exp, disc_r) = pred
        h = int(out["window_half"][idx].max())
        ml, okl = measure_in_windows(left, pl[idx], h, p.marker, bg=bg[0], expected_diameter=dl_exp[idx],
                                     expected_ratio=rl_exp[idx], radius=disc_l[idx],
                                     surround_check=p.surround_check, surround_offset_px=p.surround_offset_px,
                                     surround_level=p.surround_level, surround_support_px=p.surround_support_px)
        mr, okr = measure_in_windows(right, pr[idx], h, p.marker, bg=bg[1], expected_diameter=dr_exp[idx],
                                     expected_ratio=rr_exp[idx], radius=disc_r[idx],
                                     surround_check=p.surround_check, surround_offset_px=p.surround_offset_px,
                                     surround_level=p.surround_level, surround_support_px=p.surround_support_px)
        both = okl & okr
        both &= _mahalanobis2(ml - pl[idx], cl[idx]) <= self._gate
        both &= _mahalanobis2(mr - pr[idx], cr[idx]) <= self._gate
        out["rejected"][idx] = okl & okr & ~both
        sel = idx[both]
        if not sel.size:
            return
        xl = undistort(ml[both], self.cal.K1, self.cal.D1)
        xr = undistort(mr[both], self.cal.K2, self.cal.D2)
        ok = sampson_distance(self.cal.fundamental_matrix, xl, xr, pairwise=True) <= p.max_sampson_px
        out["rejected"][sel[~ok]] = True
        sel, xl, xr = sel[ok], xl[ok], xr[ok]
        out["position"][sel] = triangulate(self.cal, xl, xr)
        out["uv_left"][sel], out["uv_right"][sel] = ml[both][ok], mr[both][ok]
        out["source"][sel] = 1

    def _reacquire(self, left, right, rest, u, std, bg, out: dict) -> None:
        """Step 3: markers ``rest`` from full-image detections, assigned by in-plane position."""
        p = self.params
        X, dl, dr = detect_and_triangulate(self.cal, self.frame, left, right, p, bg[0], bg[1])
        if len(X) and p.surround_check:
            keep = np.ones(len(X), bool)
            R = p.protected_radius_px()
            for img, b, uv in ((left, bg[0], dl), (right, bg[1], dr)):
                contrast = _print_contrast(img, b, uv, p.marker)
                arc = surround_arc(img, uv, R + p.surround_offset_px, contrast, level=p.surround_level)
                keep &= arc <= cut_fraction(R, R + p.surround_offset_px)
            X, dl, dr = X[keep], dl[keep], dr[keep]
        if not len(X):
            return
        xy, uu = self.frame.to_membrane(X)
        rest_xy = self.markers.xy_mm[rest]
        cost = np.hypot(xy[:, None, 0] - rest_xy[None, :, 0], xy[:, None, 1] - rest_xy[None, :, 1])
        ok = cost <= p.inplane_gate_mm
        known = np.isfinite(std[rest])
        if known.any():  # gate by the prediction where one exists
            std_c = np.minimum(std[rest], 1e3)
            z = np.abs(uu[:, None] - u[None, rest]) / np.sqrt(std_c[None, :] ** 2 + 0.25)
            ok &= ~known[None, :] | (z <= np.sqrt(self._gate))
        measured = out["source"] > 0
        if measured.any():  # detections of markers already measured in a window are not candidates
            dd = np.hypot(*(xy[:, None, :] - self.markers.xy_mm[None, measured, :]).transpose(2, 0, 1))
            ok &= ~(dd < p.inplane_gate_mm).any(axis=1)[:, None]
        r, c = linear_sum_assignment(np.where(ok, cost, 1e6))
        good = ok[r, c]
        r, c = r[good], rest[c[good]]
        out["position"][c], out["uv_left"][c], out["uv_right"][c] = X[r], dl[r], dr[r]
        out["source"][c] = 2

    def track(self, left: np.ndarray, right: np.ndarray, t: float, predicted_u=None, predicted_std=None) -> FrameTracks:
        """Measure every marker in one stereo frame (steps 1-3 of the module docstring).

        Parameters
        ----------
        left, right : ndarray of uint8 (H, W)
        t : float
            Frame time, s (for the coasting prediction without an estimator).
        predicted_u, predicted_std : ndarray of shape (n_markers,), optional
            The estimator's predicted deflection and its standard deviation, mm (NaN where
            unknown). Without them each marker's last measured deflection is used.
        """
        p = self.params
        n = len(self.markers)
        u, std = self._prediction(t, predicted_u, predicted_std)
        # step 1: predicted centres, pixel covariances and expected shapes in both images
        (pl, cl, dl_exp, rl_exp), (pr, cr, dr_exp, rr_exp) = self.predict_pixels(u, np.minimum(std, 1e3))
        bg = (background(left, p.marker.diameter_px), background(right, p.marker.diameter_px))
        # search discs: the marker's expected radius (+6 %, the accepted size range) plus 1.5 px of
        # edge blur plus 3 sigma of the prediction along its larger axis; windows just hold them
        disc_l = 0.53 * dl_exp + 1.5 + 3 * np.sqrt(np.linalg.eigvalsh(cl)[:, 1])
        disc_r = 0.53 * dr_exp + 1.5 + 3 * np.sqrt(np.linalg.eigvalsh(cr)[:, 1])
        half = np.ceil(np.maximum(disc_l, disc_r) + 0.5)
        windowed = np.isfinite(std) & (half <= p.max_window_half_px)
        out = dict(position=np.full((n, 3), np.nan), uv_left=np.full((n, 2), np.nan),
                   uv_right=np.full((n, 2), np.nan), source=np.zeros(n, np.int8), rejected=np.zeros(n, bool),
                   window_half=np.where(windowed, half, 0).astype(int))
        idx = np.flatnonzero(windowed)
        if idx.size:
            pred = ((pl, cl, dl_exp, rl_exp, disc_l), (pr, cr, dr_exp, rr_exp, disc_r))
            self._measure_windows(left, right, idx, pred, bg, out)
        rest = np.flatnonzero(~windowed)
        if rest.size:
            self._reacquire(left, right, rest, u, std, bg, out)
        measured = out["source"] > 0
        if measured.any():
            _, um = self.frame.to_membrane(out["position"][measured])
            self._last_u[measured] = um
            self._last_t[measured] = t
        return FrameTracks(out["position"], out["uv_left"], out["uv_right"], pl, pr, out["window_half"], out["source"],
                           out["rejected"])


def _mahalanobis2(d: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distances of offsets d (K, 2) under covariances (K, 2, 2); inf where
    d is NaN (not measured: computed only on the finite rows, since NaN arithmetic would emit
    a RuntimeWarning per call, which costs more than the arithmetic)."""
    out = np.full(d.shape[0], np.inf)
    ok = np.isfinite(d).all(axis=1)
    d, cov = d[ok], cov[ok]
    a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    out[ok] = (c * d[:, 0] ** 2 - 2 * b * d[:, 0] * d[:, 1] + a * d[:, 1] ** 2) / (a * c - b * b)
    return out


def _print_contrast(gray: np.ndarray, bg: np.ndarray, uv: np.ndarray, marker: MarkerParams) -> np.ndarray:
    """Each detected marker's contrast: the background minus the darkest of its centre and 8
    points on the print's mid radius (a filled disc is darkest in its centre, a printed ring on
    its mid radius)."""
    ang = 2 * np.pi * np.arange(8) / 8
    mid = 0.5 * (1 + marker.ring_inner) * 0.5 * marker.diameter_px
    offs = np.vstack([[0.0, 0.0], mid * np.column_stack([np.cos(ang), np.sin(ang)])])
    pts = np.rint(uv[:, None, :] + offs[None]).astype(int)
    ui = np.clip(pts[..., 0], 0, gray.shape[1] - 1)
    vi = np.clip(pts[..., 1], 0, gray.shape[0] - 1)
    return (bg[vi, ui] - gray[vi, ui].astype(np.float32)).max(axis=1)


def calibrate_surround(frames, params: TrackerParams, *, max_refused: float = 0.1,
                       levels=(0.25, 0.35, 0.5, 0.7, 1.0)) -> float:
    """The lowest ``surround_level`` at which at most ``max_refused`` of the markers that the
    full detector finds in ``frames`` fail the surround check: on a rig whose membrane is
    textured or unevenly lit around the markers, the default level would refuse visible markers
    wholesale. (Most markers found by the full detector are wholly visible: in the simulator's
    recordings, 3-6 % of them fail at the default level.)"""
    arcs = []
    R = params.protected_radius_px()
    for gray in frames:
        d = detect_markers(gray, params.marker)
        if not len(d):
            continue
        contrast = _print_contrast(gray, background(gray, params.marker.diameter_px), d.uv, params.marker)
        arcs.append([surround_arc(gray, d.uv, R + params.surround_offset_px, contrast, level=lv) for lv in levels])
    if not arcs:
        return params.surround_level
    cut = float(cut_fraction(R, R + params.surround_offset_px))
    for i, lv in enumerate(levels):
        refused = np.concatenate([a[i] for a in arcs]) > cut
        if refused.mean() <= max_refused:
            return float(max(lv, params.surround_level))
    return float(levels[-1])


def initialise(rec, cal: StereoCalibration, *, params: TrackerParams | None = None, n_rim_frames: int = 30,
               n_marker_frames: int = 40):
    """Membrane frame and marker map from frames spread evenly over the recording.

    The paper picks the measuring points in one initialisation frame; with instruments
    covering up to half of the markers at any time, frames spread over the recording find
    every marker that is ever visible. Returns ``(frame, markers, params)``."""
    ks = np.unique(np.linspace(0, rec.n_frames - 1, min(n_rim_frames, rec.n_frames)).astype(int))
    grays = [rec.gray(int(k)) for k in ks]
    frame, _ = find_rim(cal, [g[0] for g in grays], [g[1] for g in grays])
    if params is None:
        marker = marker_params_for(cal, frame, rec.marker_diameter_mm)
        # filled discs or printed rings: from the first frame's left image
        marker = replace(marker, ring_inner=print_style(grays[0][0], marker))
        params = TrackerParams(marker=marker)
        # how uneven the membrane around a visible marker is on this rig (left images of 6 frames)
        params = replace(params, surround_level=calibrate_surround([g[0] for g in grays[::5]], params))
    ks = np.unique(np.linspace(0, rec.n_frames - 1, min(n_marker_frames, rec.n_frames)).astype(int))
    markers = build_marker_map(cal, frame, (rec.gray(int(k)) for k in ks), params)
    return frame, markers, params


def track_recording(rec, cal: StereoCalibration, frame: MembraneFrame, markers: MarkerMap,
                    params: TrackerParams, *, progress=None) -> list[FrameTracks]:
    """Vision only: track every frame, each marker predicted by its own last measurement."""
    tracker = StereoTracker(cal, frame, markers, params, marker_diameter_mm=rec.marker_diameter_mm)
    out = []
    for k in range(rec.n_frames):
        left, right = rec.gray(k)
        out.append(tracker.track(left, right, float(rec.t[k])))
        if progress is not None:
            progress(k + 1, rec.n_frames)
    return out
