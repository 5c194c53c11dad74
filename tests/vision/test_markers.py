"""Marker detection against synthetic, area-sampled discs (independent of the simulator)."""

import cv2
import numpy as np
import pytest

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


def test_surround_check_refuses_a_grazed_marker_and_keeps_one_beside_an_instrument():
    """An instrument's edge 4.5 px from a 5.5 px marker's centre hides a sliver of it: the blob
    tests still pass (the sliver barely changes its size), the surround check does not. The same
    marker with the instrument 1 px beyond its edge (wholly visible), on shading, is kept."""
    params = MarkerParams(diameter_px=11.0)
    one = dict(expected_diameter=np.array([11.0]), expected_ratio=np.array([1.0]))
    grazed = _disc_image([[50.0, 50.0]], 5.5, occluder=54.5)
    _, ok_plain = measure_in_windows(grazed, np.array([[50.0, 50.0]]), 10, params, **one)
    _, ok_checked = measure_in_windows(grazed, np.array([[50.0, 50.0]]), 10, params, surround_check=True, **one)
    assert ok_plain[0] and not ok_checked[0]
    beside = _disc_image([[50.0, 50.0]], 5.5, occluder=56.5).astype(np.float32)
    beside = np.clip(beside + 0.8 * (np.arange(120) - 60)[None, :], 0, 255).astype(np.uint8)
    uv, ok = measure_in_windows(beside, np.array([[50.3, 49.8]]), 10, params, surround_check=True, **one)
    assert ok[0]
    np.testing.assert_allclose(uv[0], [50.0, 50.0], atol=0.1)


def _ring_image(centres, radius, inner, size=(120, 120), ss=8):
    """Printed rings (radii inner * radius .. radius) on a bright background, area-sampled."""
    h, w = size
    ys, xs = np.mgrid[0:h * ss, 0:w * ss]
    u, v = (xs + 0.5) / ss - 0.5, (ys + 0.5) / ss - 0.5
    img = np.full(u.shape, 200.0)
    for cx, cy in centres:
        r2 = (u - cx) ** 2 + (v - cy) ** 2
        img[(r2 <= radius**2) & (r2 >= (inner * radius) ** 2)] = 20.0
    img = cv2.resize(img.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def test_printed_rings_are_recognised_and_measured():
    """Rings of inner radius 0.55: print_style finds them (and 0 for discs), then both detectors
    find the centres to 0.05 px (independent: the area-sampled rings)."""
    from dataclasses import replace

    from vision.markers import print_style

    centres = np.array([[30.3, 40.7], [80.55, 35.2], [60.1, 90.9]])
    params = MarkerParams(diameter_px=13.0)
    rings = _ring_image(centres, 6.5, 0.55)
    assert print_style(_disc_image(centres, 6.5), params) == 0.0
    rho = print_style(rings, params)
    assert rho == pytest.approx(0.55, abs=0.08)
    assert len(detect_markers(rings, params)) == 0          # as discs, rings are refused (a bright centre)
    ring_params = replace(params, ring_inner=rho)
    d = detect_markers(rings, ring_params)
    nearest = np.linalg.norm(centres[:, None] - d.uv[None], axis=2).argmin(axis=1)
    assert len(d) == 3 and sorted(nearest.tolist()) == [0, 1, 2]
    np.testing.assert_allclose(d.uv[nearest], centres, atol=0.05)
    uv, ok = measure_in_windows(rings, centres + [0.7, -0.5], 11, ring_params, expected_diameter=np.full(3, 13.0),
                                expected_ratio=np.ones(3), surround_check=True)
    assert ok.all()
    np.testing.assert_allclose(uv, centres, atol=0.05)
    _, ok_as_disc = measure_in_windows(rings, centres, 11, params, expected_diameter=np.full(3, 13.0),
                                       expected_ratio=np.ones(3))
    assert not ok_as_disc.any()                              # an annulus's moments are not a disc's

