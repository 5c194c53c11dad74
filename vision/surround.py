"""Is a marker cut? The occlusion test of the ring around it (:func:`surround_arc`) and the
fraction of the ring a straight edge through the marker's edge covers (:func:`cut_fraction`).
The tracker refuses a measurement whose surround is more foreign than that
(:mod:`vision.tracking`)."""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = ["surround_arc", "cut_fraction", "RING_SAMPLES"]

#: Samples on the ring around a marker that :func:`surround_arc` reads.
RING_SAMPLES = 32


#: Pixels between the rings and the edge of the blurred crop (the blur's kernel reaches 3).
RING_MARGIN = 6


def surround_arc(gray: np.ndarray, uv: np.ndarray, radius: np.ndarray, contrast: np.ndarray, *,
                 level: float = 0.25) -> np.ndarray:
    """The fraction of the ring around each marker that something other than the membrane covers.

    The image (lightly blurred) is read at :data:`RING_SAMPLES` points on the circle of
    ``radius`` (px) around each centre ``uv`` (K, 2); a sample is foreign where it differs from
    the ring's median by more than ``level`` times the marker's ``contrast`` (darker or
    brighter: an instrument, the rim's wall, a highlight on metal). Returns the fraction (K,)
    of foreign samples (1 where the ring leaves the image).

    Geometry makes this a test of occlusion: a straight edge at distance ``d`` from the centre
    covers the fraction ``arccos(d / radius) / pi`` of the ring, so a marker of radius ``R`` is
    cut (``d < R``) exactly when more than ``arccos(R / radius) / pi`` of the ring is foreign
    (:func:`cut_fraction`); an instrument merely beside a marker covers less.
    """
    uv = np.asarray(uv, float).reshape(-1, 2)
    K = uv.shape[0]
    if K == 0:
        return np.ones(0)
    H, W = gray.shape
    r = np.ascontiguousarray(np.broadcast_to(np.asarray(radius, float).reshape(-1), (K,)))
    c = np.ascontiguousarray(np.broadcast_to(np.asarray(contrast, float).reshape(-1), (K,)))
    if _ring_coords is None:
        return _surround_arc_numpy(gray, uv, r, c, level)
    # the rings' samples (float32) and which rings lie inside the image, then the crop around
    # them (RING_MARGIN px beyond, or the image's own edge: the blur's 7-tap kernel and the
    # bilinear read need 4, and give the same values there as a blur of the whole image)
    mu, mv, inside, box = _ring_coords(np.ascontiguousarray(uv), r, _COS, _SIN, W, H, RING_MARGIN)
    out = np.ones(K)
    if not inside.any():
        return out
    x0, y0, x1, y1 = box
    img = cv2.GaussianBlur(gray[y0:y1, x0:x1].astype(np.float32), (0, 0), 0.8)
    ring = cv2.remap(img, mu, mv, cv2.INTER_LINEAR)         # (crop coordinates, the rings inside)
    out[inside] = _ring_fractions(ring, c[inside], float(level))
    return out


def _surround_arc_numpy(gray, uv, r, c, level):
    """:func:`surround_arc` in numpy (where numba is missing); the compiled passes equal it."""
    K = uv.shape[0]
    out = np.ones(K)
    H, W = gray.shape
    mu = (uv[:, :1] + r[:, None] * _COS[None]).astype(np.float32)
    mv = (uv[:, 1:] + r[:, None] * _SIN[None]).astype(np.float32)
    inside = np.isfinite(uv).all(axis=1) & np.isfinite(r)
    inside &= (mu.min(axis=1) >= 1) & (mv.min(axis=1) >= 1) & (mu.max(axis=1) <= W - 2) & (mv.max(axis=1) <= H - 2)
    if not inside.any():
        return out
    mu_in, mv_in = mu[inside], mv[inside]
    x0, y0 = max(int(mu_in.min()) - RING_MARGIN, 0), max(int(mv_in.min()) - RING_MARGIN, 0)
    x1, y1 = min(int(mu_in.max()) + RING_MARGIN + 1, W), min(int(mv_in.max()) + RING_MARGIN + 1, H)
    img = cv2.GaussianBlur(gray[y0:y1, x0:x1].astype(np.float32), (0, 0), 0.8)
    ring = cv2.remap(img, mu_in - np.float32(x0), mv_in - np.float32(y0), cv2.INTER_LINEAR)
    # each ring's median as np.median takes it (the mean of the two middle values, in float32),
    # from one partition: np.median's own overhead is several times the arithmetic here
    mid = RING_SAMPLES // 2
    part = np.partition(ring, (mid - 1, mid), axis=1)
    dev = np.abs(ring - ((part[:, mid - 1] + part[:, mid]) / np.float32(2))[:, None])
    out[inside] = (dev > level * c[inside, None]).mean(axis=1)
    return out


_ANGLES = 2 * np.pi * np.arange(RING_SAMPLES) / RING_SAMPLES
_COS, _SIN = np.cos(_ANGLES), np.sin(_ANGLES)      # numpy's, so that both paths sample the same points


def _ring_coords_py(uv, r, cos, sin, W, H, margin):  # pragma: no cover - compiled
    """The samples of the rings inside the image, in the coordinates of the crop around them,
    which rings those are, and the crop ``(x0, y0, x1, y1)``: the numpy path's values."""
    K, S = uv.shape[0], cos.shape[0]
    mu, mv = np.empty((K, S), np.float32), np.empty((K, S), np.float32)
    inside = np.zeros(K, np.bool_)
    n = 0
    lo_u = lo_v = np.float32(np.inf)
    hi_u = hi_v = np.float32(-np.inf)
    for k in range(K):
        u, v, rk = uv[k, 0], uv[k, 1], r[k]
        umin = vmin = np.float32(np.inf)
        umax = vmax = np.float32(-np.inf)
        for s in range(S):
            a = np.float32(u + rk * cos[s])
            b = np.float32(v + rk * sin[s])
            mu[k, s], mv[k, s] = a, b
            umin, umax = min(umin, a), max(umax, a)
            vmin, vmax = min(vmin, b), max(vmax, b)
        inside[k] = (math.isfinite(u) and math.isfinite(v) and math.isfinite(rk) and umin >= 1 and vmin >= 1
                     and umax <= W - 2 and vmax <= H - 2)
        if inside[k]:
            n += 1
            lo_u, hi_u = min(lo_u, umin), max(hi_u, umax)
            lo_v, hi_v = min(lo_v, vmin), max(hi_v, vmax)
    box = np.zeros(4, np.int64)
    if n == 0:
        return mu[:0], mv[:0], inside, box
    x0, y0 = max(int(lo_u) - margin, 0), max(int(lo_v) - margin, 0)
    box[0], box[1] = x0, y0
    box[2], box[3] = min(int(hi_u) + margin + 1, W), min(int(hi_v) + margin + 1, H)
    mu_in, mv_in = np.empty((n, S), np.float32), np.empty((n, S), np.float32)
    j = 0
    fx, fy = np.float32(x0), np.float32(y0)
    for k in range(K):
        if inside[k]:
            for s in range(S):
                mu_in[j, s] = mu[k, s] - fx
                mv_in[j, s] = mv[k, s] - fy
            j += 1
    return mu_in, mv_in, inside, box


def _ring_fractions_py(ring, c, level):  # pragma: no cover - compiled
    """Each ring's fraction of samples farther than ``level * c`` from its median (the mean of
    its two middle values, in float32, as np.median takes it)."""
    n, S = ring.shape
    mid = S // 2
    out = np.empty(n)
    srt = np.empty(S, np.float32)
    for k in range(n):
        for s in range(S):
            srt[s] = ring[k, s]
        srt.sort()
        med = (srt[mid - 1] + srt[mid]) / np.float32(2)
        lim = level * c[k]
        cnt = 0
        for s in range(S):
            if abs(ring[k, s] - med) > lim:
                cnt += 1
        out[k] = cnt / S
    return out


try:
    from numba import njit

    _ring_coords = njit(cache=True)(_ring_coords_py)
    _ring_fractions = njit(cache=True)(_ring_fractions_py)
except ImportError:  # pragma: no cover - exercised only without numba
    _ring_coords = _ring_fractions = None


def cut_fraction(marker_radius, ring_radius) -> np.ndarray:
    """The fraction of a ring of ``ring_radius`` that a straight edge through the edge of a
    concentric marker of ``marker_radius`` covers: ``arccos(R / rho) / pi``."""
    return np.arccos(np.clip(np.asarray(marker_radius, float) / np.asarray(ring_radius, float), -1, 1)) / np.pi
