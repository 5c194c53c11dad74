"""The windows' compiled darkness and moments (vision/windows.py) against the array form of
vision.markers, on synthetic area-sampled discs."""

import numpy as np

from vision.windows import window_moments

from .test_markers import _disc_image


def test_compiled_window_moments_equal_the_array_form():
    """The compiled pass over the windows (vision.windows.window_moments) gives the window indices,
    rounded centres, contrasts and raw blob moments of the array form (_window_darkness then
    _blob_moments, plain numpy), on discs with noise, centres near and beyond the image's edge,
    a NaN centre, and with and without search radii."""
    from vision.markers import _blob_moments, _window_darkness, background

    rng = np.random.default_rng(3)
    centres = np.column_stack([rng.uniform(8, 112, 12), rng.uniform(8, 112, 12)])
    img = _disc_image(centres, 5.0)
    img = np.clip(img.astype(int) + rng.integers(-6, 7, img.shape), 0, 255).astype(np.uint8)
    bg = background(img, 10.0)
    predicted = np.vstack([centres + rng.normal(0, 0.7, centres.shape), [[2.0, 60.0], [119.4, 3.0], [np.nan, 5.0]]])
    for half, radius in ((10, None), (8, rng.uniform(4, 12, predicted.shape[0])),
                         (12, np.full(predicted.shape[0], 3.0))):
        idx, ci, diff = _window_darkness(img, bg, predicted, half, radius)
        c, m = _blob_moments(diff, half)
        idx2, ci2, c2, m2 = window_moments(img, bg, predicted, half, radius)
        np.testing.assert_array_equal(idx2, idx)
        np.testing.assert_array_equal(ci2[idx], ci[idx])
        np.testing.assert_array_equal(c2, c)
        np.testing.assert_allclose(m2, m, rtol=1e-6, atol=1e-9)
        assert idx.size >= 8


def test_compiled_blob_shapes_equal_the_array_form():
    """The compiled acceptance of the blobs (vision.windows.window_shapes) gives the centres and the
    accepted windows of the array form (vision.markers.blob_shapes, plain numpy) exactly: on the
    moments of real windows, and on rows made to sit at each test's edge (no weight, a
    degenerate blob, the contrast and size limits, a ratio below the bound)."""
    from vision.markers import background, blob_shapes
    from vision.windows import window_shapes

    rng = np.random.default_rng(8)
    centres = np.column_stack([rng.uniform(8, 112, 14), rng.uniform(8, 112, 14)])
    img = np.clip(_disc_image(centres, 5.0).astype(int) + rng.integers(-6, 7, (120, 120)), 0, 255).astype(np.uint8)
    _, _, c, m = window_moments(img, background(img, 10.0), centres + rng.normal(0, 0.7, centres.shape), 9, None)
    extra = np.array([[0.0, 0, 0, 0, 0, 0, 0],               # no weight at all
                      [50.0, 5, -5, 1.0, 1.0, -1.0, 40],      # a line: one eigenvalue zero
                      [200.0, 3, 4, 800, 800, 0, 60],         # a round blob
                      [200.0, 3, 4, 2000, 300, 0, 60],        # an elongated one
                      [200.0, 0, 0, 1200, 1200, 0, 1e6]])     # not compact
    m = np.vstack([m, extra, extra * np.array([1, 1, 1, 1.37, 0.81, 1, 1])])
    c = np.concatenate([c, np.float32([10, 39.99999, 40, 40.00001, 200, 41, 60, 39, 90, 45])])
    exp_m = rng.uniform(7, 13, m.shape[0])
    exp_m[-3:] = 2 * (np.sqrt(800 / 200) * 2) / 1.0          # the round blob's own diameter: at the limit
    for min_ratio in (np.full(m.shape[0], 0.6), rng.uniform(0.3, 0.95, m.shape[0])):
        for low, high in ((0.85, 1.10), (0.5, 2.0)):
            got = window_shapes(m, c, exp_m, min_ratio, 40.0, low, high)
            want = blob_shapes(m, c, exp_m, min_ratio, 40.0, low, high)
            for g, w in zip(got, want):
                np.testing.assert_array_equal(g, w)
            assert want[2].any() and not want[2].all()
