"""The reported sigma's scale from the run's own recent innovations (estimator/calibration.py)."""

import numpy as np
from scipy import stats

from estimator.calibration import (
    BLOCK_FRAMES,
    MIN_VALUES,
    ONE_SIGMA,
    WINDOW_S,
    innovation_scale,
)


def _errors(c, F=1000, n=20, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(F) / 72
    sigma = rng.uniform(0.05, 0.5, (F, n))
    prior = rng.normal(size=(F, n))
    measured = prior + c * sigma * rng.normal(size=(F, n))     # errors c times the stated sigma
    used = rng.random((F, n)) < 0.5
    return t, measured, prior, sigma, used


def test_one_sigma_is_the_gaussian_fraction():
    assert abs(ONE_SIGMA - (stats.norm.cdf(1) - stats.norm.cdf(-1))) < 1e-15


def test_scale_recovers_how_far_the_stated_sigma_is_off():
    """Errors drawn c times the stated sigma: the scale is c (the 68.3 % quantile of |N(0, c^2)|
    is c), to the sampling error of about 700 values a window (3.6 %); 1 before a window has
    MIN_VALUES."""
    for c in (0.4, 1.0, 2.5):
        t, measured, prior, sigma, used = _errors(c)
        s = innovation_scale(t, measured, prior, sigma, used)
        late = t >= WINDOW_S + BLOCK_FRAMES / 72
        assert np.all(np.abs(s[late] / c - 1) < 0.15), (c, s[late].min(), s[late].max())   # 4 sampling sd
        assert abs(np.median(s[late]) / c - 1) < 0.02
        assert s[0] == 1.0
        z = np.abs(measured - prior)[late] / (s[late, None] * sigma[late])     # the scaled sigma is honest
        assert abs(np.mean(z[used[late]] < 1) - ONE_SIGMA) < 0.01


def test_scale_is_causal_and_ignores_values_not_used():
    """A frame's scale comes from the window before its block: changing the measurements of frame
    k changes no scale up to the block after k; values the filter did not use (an outlier the
    gate rejected, a missing marker) change nothing."""
    t, measured, prior, sigma, used = _errors(1.0)
    s = innovation_scale(t, measured, prior, sigma, used)
    k = 500
    changed = measured.copy()
    changed[k] += 10.0
    s2 = innovation_scale(t, changed, prior, sigma, used)
    first = (k // BLOCK_FRAMES + 1) * BLOCK_FRAMES           # the first block whose window holds frame k
    np.testing.assert_array_equal(s2[:first], s[:first])
    assert not np.array_equal(s2[first:], s[first:])
    ignored = measured.copy()
    ignored[~used] = 1e6
    np.testing.assert_array_equal(innovation_scale(t, ignored, prior, sigma, used), s)
    few = innovation_scale(t, measured, prior, sigma, np.zeros_like(used))       # nothing used: the model's sigma
    np.testing.assert_array_equal(few, np.ones(t.size))
    assert MIN_VALUES > 1


def test_frame_by_frame_gives_the_whole_runs_factors():
    """InnovationScale, fed frame by frame as the per-frame API would, gives the factors of
    innovation_scale over the whole run (with gaps in time and frames with nothing used)."""
    import pytest

    from estimator.calibration import InnovationScale

    t, measured, prior, sigma, used = _errors(1.7, F=400)
    t = t.copy()
    t[200:] += 0.7                                   # a gap
    used[100:130] = False                            # frames with nothing used
    batch = innovation_scale(t, measured, prior, sigma, used)
    cal = InnovationScale()
    online = []
    for k in range(t.size):
        online.append(cal.scale_for(t[k]))
        cal.add(t[k], measured[k], prior[k], sigma[k], used[k])
    np.testing.assert_array_equal(np.array(online), batch)
    with pytest.raises(ValueError, match="go backwards"):
        cal.add(t[0], measured[0], prior[0], sigma[0], used[0])
    with pytest.raises(ValueError, match="positive number"):
        InnovationScale(window_s=float("nan"))
