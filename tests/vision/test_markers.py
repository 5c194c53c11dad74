"""Marker detection against synthetic, area-sampled discs (independent of the simulator)."""

import cv2
import numpy as np

from vision.markers import MarkerParams, detect_markers, measure_in_windows


def _disc_image(centres, radius, size=(120, 120), ss=8, occluder=None):
    """Dark discs on a bright background, area-sampled (independent of the simulator)."""
    h, w = size
    ys, xs = np.mgrid[0:h * ss, 0:w * ss]
    u, v = (xs + 0.5) / ss - 0.5, (ys + 0.5) / ss - 0.5
    img = np.full(u.shape, 200.0)
    for cx, cy in centres:
        img[(u - cx) ** 2 + (v - cy) ** 2 <= radius**2] = 20.0
    if occluder is not None:
        img[u > occluder] = 110.0
    img = cv2.resize(img.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def test_detectors_find_disc_centres():
    centres = np.array([[30.3, 40.7], [80.55, 35.2], [60.1, 90.9]])
    img = _disc_image(centres, 5.5)
    d = detect_markers(img, MarkerParams(diameter_px=11.0))
    assert len(d) == 3
    # each true centre has exactly one detection, within 0.05 px (independent: the area-sampled discs)
    nearest = np.linalg.norm(centres[:, None] - d.uv[None], axis=2).argmin(axis=1)
    assert sorted(nearest.tolist()) == [0, 1, 2]
    np.testing.assert_allclose(d.uv[nearest], centres, atol=0.05)
    # the fitted ellipse of a disc of radius 5.5 px is a circle of diameter 11 px (the edge of the area-sampled disc)
    np.testing.assert_allclose(d.axes[nearest], 11.0, atol=0.6)
    assert np.all(d.contrast > 150)  # 200 - 20 gray levels, less the blur of the sampling
    uv, ok = measure_in_windows(img, centres + [0.8, -0.6], 10, MarkerParams(diameter_px=11.0),
                                expected_diameter=np.full(3, 11.0), expected_ratio=np.ones(3))
    assert ok.all()
    np.testing.assert_allclose(uv, centres, atol=0.05)


def test_window_rejects_a_half_hidden_marker():
    img = _disc_image([[50.0, 50.0]], 5.5, occluder=51.5)  # an instrument over the right part
    uv, ok = measure_in_windows(img, np.array([[50.0, 50.0]]), 10, MarkerParams(diameter_px=11.0),
                                expected_diameter=np.array([11.0]), expected_ratio=np.array([1.0]))
    assert not ok[0]
