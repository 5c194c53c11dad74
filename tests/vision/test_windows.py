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
