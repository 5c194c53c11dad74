"""Is a marker cut? The occlusion test of the ring around it (:func:`surround_arc`) and the
fraction of the ring a straight edge through the marker's edge covers (:func:`cut_fraction`).
The tracker refuses a measurement whose surround is more foreign than that
(:mod:`vision.tracking`)."""

from __future__ import annotations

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
    out = np.ones(K)
    if K == 0:
        return out
    H, W = gray.shape
    r = np.broadcast_to(np.asarray(radius, float).reshape(-1), (K,))
    c = np.broadcast_to(np.asarray(contrast, float).reshape(-1), (K,))
    ang = 2 * np.pi * np.arange(RING_SAMPLES) / RING_SAMPLES
    mu = (uv[:, :1] + r[:, None] * np.cos(ang)[None]).astype(np.float32)
    mv = (uv[:, 1:] + r[:, None] * np.sin(ang)[None]).astype(np.float32)
    inside = np.isfinite(uv).all(axis=1) & np.isfinite(r)
    inside &= (mu.min(axis=1) >= 1) & (mv.min(axis=1) >= 1) & (mu.max(axis=1) <= W - 2) & (mv.max(axis=1) <= H - 2)
    if not inside.any():
        return out
    # the blur only where the rings are: a crop RING_MARGIN px beyond them (the blur's 7-tap
    # kernel and the bilinear read need 4), or the image's own edge, gives the same values there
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


def cut_fraction(marker_radius, ring_radius) -> np.ndarray:
    """The fraction of a ring of ``ring_radius`` that a straight edge through the edge of a
    concentric marker of ``marker_radius`` covers: ``arccos(R / rho) / pi``."""
    return np.arccos(np.clip(np.asarray(marker_radius, float) / np.asarray(ring_radius, float), -1, 1)) / np.pi
