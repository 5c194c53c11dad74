"""The windows' darkness and blob moments of :func:`vision.markers.measure_in_windows`, in one
compiled (numba) pass over the windows: what the tracking in search windows spends most of its
time on besides the surround test. Equal to the array form in :mod:`vision.markers`, which runs
where numba is missing."""

from __future__ import annotations

import numpy as np

__all__ = ["window_moments", "window_shapes", "HAVE_NUMBA"]


def window_moments(gray: np.ndarray, bg: np.ndarray, centers: np.ndarray, half: int, radius):
    """:func:`vision.markers._window_darkness` then ``_blob_moments`` in one compiled pass over the windows
    (no window arrays): ``(idx, ci, c, m)``, equal to theirs (the darkness and the blob's weights
    float32 as there; the moments summed in float64, which here gives the same values)."""
    centers = np.ascontiguousarray(centers, dtype=np.float64)
    rad = (np.full(centers.shape[0], float(half)) if radius is None
           else np.ascontiguousarray(radius, dtype=np.float64).reshape(-1))
    return _moments_kernel(np.ascontiguousarray(gray), np.ascontiguousarray(bg, dtype=np.float32), centers, rad,
                           int(half))


def _moments_kernel_py(gray, bg, centers, radius, half):  # pragma: no cover - compiled
    H, W = gray.shape
    K = centers.shape[0]
    ci = np.empty((K, 2), np.int64)
    keep = np.zeros(K, np.bool_)
    for k in range(K):
        for d in range(2):
            v = centers[k, d]
            ci[k, d] = np.int64(np.rint(v)) if np.isfinite(v) else -1000000
        keep[k] = ci[k, 0] >= half and ci[k, 1] >= half and ci[k, 0] < W - half and ci[k, 1] < H - half
    idx = np.flatnonzero(keep)
    n = 2 * half + 1
    c = np.zeros(idx.size, np.float32)
    m = np.zeros((idx.size, 7))
    diff = np.empty(n * n, np.float32)
    for r in range(idx.size):
        k = idx[r]
        u0, v0 = ci[k, 0], ci[k, 1]
        fx, fy = np.float32(centers[k, 0] - u0), np.float32(centers[k, 1] - v0)
        rad = np.float32(min(radius[k], float(half)))
        rad2 = rad * rad
        cmax = np.float32(-np.inf)
        q = 0
        for a in range(n):
            oy = np.float32(a - half)
            for b in range(n):
                ox = np.float32(b - half)
                dx, dy = ox - fx, oy - fy
                if dx * dx + dy * dy > rad2:
                    d = np.float32(0.0)
                else:
                    d = bg[v0 + a - half, u0 + b - half] - np.float32(gray[v0 + a - half, u0 + b - half])
                diff[q] = d
                if d > cmax:
                    cmax = d
                q += 1
        c[r] = cmax
        cut = np.float32(0.25) * cmax
        s0 = s1 = s2 = s3 = s4 = s5 = 0.0
        cnt = 0
        q = 0
        for a in range(n):
            oy = float(a - half)
            for b in range(n):
                w = diff[q] - cut
                q += 1
                if w > 0:
                    ox = float(b - half)
                    wf = float(w)
                    s0 += wf
                    s1 += wf * ox
                    s2 += wf * oy
                    s3 += wf * ox * ox
                    s4 += wf * oy * oy
                    s5 += wf * ox * oy
                    cnt += 1
        m[r, 0], m[r, 1], m[r, 2], m[r, 3], m[r, 4], m[r, 5], m[r, 6] = s0, s1, s2, s3, s4, s5, cnt
    return idx, ci, c, m


def _shapes_kernel_py(m, c, exp_m, min_ratio, min_contrast, low, high):  # pragma: no cover - compiled
    K = m.shape[0]
    mu, mv = np.empty(K), np.empty(K)
    good = np.zeros(K, np.bool_)
    cmin = np.float32(min_contrast)                   # a float32 contrast against a weak Python float
    area = 1.6 * np.pi
    for k in range(K):
        s = m[k, 0]
        ss = s if s > 0 else 1.0
        a, b = m[k, 1] / ss, m[k, 2] / ss
        mu[k], mv[k] = a, b
        cuu = m[k, 3] / ss - a * a
        cvv = m[k, 4] / ss - b * b
        cuv = m[k, 5] / ss - a * b
        tr, det = cuu + cvv, cuu * cvv - cuv * cuv
        q = tr * tr / 4 - det
        disc = np.sqrt(q if not q < 0 else 0.0)       # np.maximum's NaN rule
        l1, l2 = tr / 2 + disc, tr / 2 - disc
        l1 = l1 if not l1 < 1e-9 else 1e-9
        l2 = l2 if not l2 < 1e-9 else 1e-9
        dmean = 2 * (np.sqrt(l1) + np.sqrt(l2))
        half = dmean / 2 + 1.0
        good[k] = (c[k] >= cmin and s > 0 and dmean >= low * exp_m[k] and dmean <= high * exp_m[k]
                   and np.sqrt(l2 / l1) >= min_ratio[k] and m[k, 6] <= area * (half * half))
    return mu, mv, good


def window_shapes(m, c, exp_m, min_ratio, min_contrast: float, low: float, high: float):
    """:func:`vision.markers.blob_shapes` compiled: the same ``(mu, mv, good)``."""
    return _shapes_kernel(m, c, exp_m, min_ratio, min_contrast, low, high)


try:
    from numba import njit

    _moments_kernel = njit(cache=True)(_moments_kernel_py)
    _shapes_kernel = njit(cache=True)(_shapes_kernel_py)
    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without numba
    _moments_kernel = _shapes_kernel = None
    HAVE_NUMBA = False
