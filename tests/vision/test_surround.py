"""The surround's occlusion test against its closed form (vision.surround)."""

import numpy as np
import pytest

from vision.surround import RING_SAMPLES, cut_fraction, surround_arc


def test_surround_arc_of_a_straight_edge_is_its_closed_form_angle():
    """A dark half-plane u > u0 covers arccos(d / rho) / pi of a ring of radius rho whose centre
    lies d = u0 - u_c from its edge (closed form), whatever the shading beside it."""
    rho = 8.0
    for d in (3.0, 5.5, 7.0):
        img = np.full((100, 120), 200.0, np.float32) + 0.4 * np.arange(120)[None, :]   # shading
        img[:, int(50 + d):] = 90.0                            # an instrument, its edge at u = 50 + d - 0.5
        arc = surround_arc(img, np.array([[50.0, 50.0]]), rho, 150.0)[0]
        expected = np.arccos((int(50 + d) - 0.5 - 50) / rho) / np.pi
        assert arc == pytest.approx(expected, abs=1.5 / RING_SAMPLES)   # the ring's samples
    assert cut_fraction(5.5, 7.5) == pytest.approx(np.arccos(5.5 / 7.5) / np.pi)
    assert surround_arc(np.full((50, 50), 200, np.uint8), np.array([[2.0, 25.0]]), 8.0, 150.0)[0] == 1.0


def test_the_blurred_crop_reads_what_the_whole_blurred_image_reads():
    """The rings are read from a blur of a crop around them; the same samples read from OpenCV's
    blur of the whole image (the reference, computed here) give the same fractions, for rings
    anywhere, touching the image's edges included."""
    import cv2

    rng = np.random.default_rng(5)
    img = np.clip(rng.normal(120, 40, (140, 160)), 0, 255).astype(np.uint8)
    uv = np.column_stack([rng.uniform(-3, 163, 60), rng.uniform(-3, 143, 60)])
    radius, contrast = rng.uniform(3, 14, 60), rng.uniform(10, 80, 60)
    got = surround_arc(img, uv, radius, contrast)
    ang = 2 * np.pi * np.arange(RING_SAMPLES) / RING_SAMPLES
    mu = (uv[:, :1] + radius[:, None] * np.cos(ang)[None]).astype(np.float32)
    mv = (uv[:, 1:] + radius[:, None] * np.sin(ang)[None]).astype(np.float32)
    inside = (mu.min(axis=1) >= 1) & (mv.min(axis=1) >= 1) & (mu.max(axis=1) <= 160 - 2) & (mv.max(axis=1) <= 140 - 2)
    ring = cv2.remap(cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.8), mu[inside], mv[inside], cv2.INTER_LINEAR)
    want = np.ones(60)
    want[inside] = (np.abs(ring - np.median(ring, axis=1, keepdims=True)) > 0.25 * contrast[inside, None]).mean(axis=1)
    assert inside.sum() >= 30 and (~inside).sum() >= 3
    np.testing.assert_array_equal(got, want)
    # one ring alone, its crop at the image's corner
    one = surround_arc(img, uv[inside][:1], radius[inside][:1], contrast[inside][:1])
    np.testing.assert_array_equal(one, want[inside][:1])


def test_the_compiled_passes_equal_the_numpy_path():
    """surround_arc's compiled passes give the numpy path's fractions exactly: rings anywhere
    (off the image, NaN centres, zero radius), scalar and per-ring radius and contrast."""
    from vision import surround

    assert surround._ring_coords is not None       # numba is a dependency: the compiled passes exist
    rng = np.random.default_rng(11)
    for trial in range(20):
        H, W = rng.integers(30, 200, 2)
        img = np.clip(rng.normal(120, 50, (H, W)), 0, 255).astype(np.uint8)
        K = int(rng.integers(1, 40))
        uv = np.column_stack([rng.uniform(-5, W + 5, K), rng.uniform(-5, H + 5, K)])
        uv[rng.random(K) < 0.1] = np.nan
        radius = rng.uniform(0, 15, K) if trial % 2 else 6.5
        contrast = rng.uniform(5, 80, K) if trial % 3 else 40.0
        level = float(rng.uniform(0.1, 1.0))
        got = surround_arc(img, uv, radius, contrast, level=level)
        r = np.broadcast_to(np.asarray(radius, float), (K,))
        c = np.broadcast_to(np.asarray(contrast, float), (K,))
        want = surround._surround_arc_numpy(img, uv, r, c, level)
        np.testing.assert_array_equal(got, want)
