"""The reported sigma's scale from the run's own recent innovations (estimator/calibration.py)."""

import numpy as np
from scipy import stats

from estimator.run.calibration import BLOCK_FRAMES, MIN_VALUES, ONE_SIGMA, WINDOW_S, ahead_std, innovation_scale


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

    from estimator.run.calibration import InnovationScale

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


def _ahead_errors(tau, F=1500, n=24, lead=0.1, seed=1):
    """Predictions ``lead`` ahead whose errors are N(0, a_m^2 + tau^2): a marker's own sigma a_m
    (the reported prior sigma) and a lead's error tau common to all markers."""
    rng = np.random.default_rng(seed)
    t = np.arange(F) / 72
    a = np.tile(rng.uniform(0.05, 0.4, n), (F, 1))
    truth = rng.normal(size=(F, n))
    ahead = truth + np.sqrt(a ** 2 + tau ** 2) * rng.normal(size=(F, n))
    used = rng.random((F, n)) < 0.5
    scored = np.arange(n) < n // 2                    # the measurement markers; the rest held out
    return t, truth, ahead, a, used, scored, lead


def test_ahead_sigma_recovers_the_leads_common_error():
    """With errors N(0, a^2 + tau^2), the sigma ahead is sqrt(a^2 + tau^2) to the sampling error,
    and ONE_SIGMA of the held-out markers' errors (never used for it) fall within it."""
    for tau in (0.0, 0.3, 1.0):
        t, truth, ahead, a, used, scored, lead = _ahead_errors(tau)
        s = ahead_std(t, [lead], truth, ahead[None], a, used, scored)[0]
        late = t >= lead + WINDOW_S + BLOCK_FRAMES / 72
        assert np.isfinite(s[late]).all()
        c = np.sqrt(np.maximum(s[late] ** 2 - a[late] ** 2, 0.0))      # the lead's error it found
        if tau > 0:
            assert abs(np.median(c) / tau - 1) < 0.05, (tau, np.median(c))
        else:
            assert np.median(c) < 0.1                                    # a^2 alone already covers
        z = np.abs(ahead - truth)[late][:, ~scored] / s[late][:, ~scored]
        assert abs(np.mean(z <= 1) - ONE_SIGMA) < 0.02, (tau, np.mean(z <= 1))
        first = int(np.searchsorted(t, lead - 1e-9))                     # no prediction made yet
        assert np.isnan(s[:first]).all()


def test_ahead_sigma_is_the_root_of_the_quantile_condition():
    """The closed form c^2 = quantile(e^2 - a^2) against scipy's brentq on the condition itself:
    ONE_SIGMA of the window's |e| / sqrt(a^2 + c^2) at most 1 (heavy-tailed errors)."""
    from scipy.optimize import brentq

    from estimator.run.horizon import lead_source_frames

    rng = np.random.default_rng(3)
    t, truth, ahead, a, used, scored, lead = _ahead_errors(0.5)
    ahead = truth + 0.4 * rng.standard_t(2.5, size=truth.shape)            # heavy tails, not Gaussian
    s = ahead_std(t, [lead], truth, ahead[None], a, used, scored)[0]
    j = lead_source_frames(t, lead)
    for k in (400, 777, 1400):
        b = (j[k] // BLOCK_FRAMES) * BLOCK_FRAMES
        lo = int(np.searchsorted(t, t[b] - WINDOW_S, side="left"))
        rows = np.arange(lo, b + 1)
        src = lead_source_frames(t, lead)[rows] + 1
        m = used[rows] & scored[None, :]
        e, av = np.abs(ahead - truth)[rows][m], a[src][m]
        def condition(c, e=e, av=av):
            return np.mean(e / np.sqrt(av ** 2 + c ** 2) <= 1) - ONE_SIGMA - 1e-9

        root = brentq(condition, 0.0, 50.0, xtol=1e-12)
        c = np.sqrt(s[k] ** 2 - a[j[k] + 1] ** 2)
        # the empirical fraction steps at the data: the closed form's root lies on the same step
        assert abs(np.mean(e / np.sqrt(av ** 2 + c[0] ** 2) <= 1) - np.mean(e / np.sqrt(av ** 2 + root ** 2) <= 1)) \
            <= 1.0 / e.size + 1e-12
        assert abs(c[0] - root) / root < 0.02


def test_ahead_sigma_is_causal():
    """A prediction made at frame j takes its sigma from predicted frames known at j: changing the
    measurement of frame k changes no sigma of a prediction made in a block that starts before k."""
    from estimator.run.horizon import lead_source_frames

    t, truth, ahead, a, used, scored, lead = _ahead_errors(0.3)
    s = ahead_std(t, [lead], truth, ahead[None], a, used, scored)[0]
    k = 700
    changed = truth.copy()
    changed[k] += 10.0
    used[k] = True
    s2 = ahead_std(t, [lead], changed, ahead[None], a, used, scored)[0]
    j = lead_source_frames(t, lead)
    before = (j // BLOCK_FRAMES) * BLOCK_FRAMES < k
    np.testing.assert_array_equal(s2[before], s[before])
    assert not np.array_equal(s2[~before], s[~before])


def test_ahead_sigma_starts_afresh_with_a_new_regime():
    """Errors of a lead's common size 0.1 before a restart at 7 s and 1.0 after it: a second after
    the restart the sigma is the new regime's (not a mix with the old one's); just after it, with
    too few new predictions scored, it is the largest the run has had so far."""
    from estimator.run.horizon import lead_source_frames

    t, truth, ahead, a, used, scored, lead = _ahead_errors(0.1, F=1500)
    rng = np.random.default_rng(5)
    a = np.full_like(a, 0.01)
    start = 7.0
    j = lead_source_frames(t, lead)
    made = np.where(j >= 0, t[np.maximum(j, 0)], -np.inf)
    tau = np.where(made >= start, 1.0, 0.1)[:, None]
    ahead = truth + np.sqrt(a ** 2 + tau ** 2) * rng.normal(size=truth.shape)
    s = ahead_std(t, [lead], truth, ahead[None], a, used, scored, regime_starts=[start])[0]
    mixed = ahead_std(t, [lead], truth, ahead[None], a, used, scored)[0]
    c = np.sqrt(np.maximum(s[:, 0] ** 2 - a[:, 0] ** 2, 0.0))
    late = made >= start + WINDOW_S + lead + BLOCK_FRAMES / 72       # a whole window of the new regime
    assert abs(np.median(c[late]) - 1.0) < 0.05
    soon = (made >= start) & (made < start + lead)                  # no prediction of the new regime scored
    before = np.isfinite(s[:, 0]) & (made < start)                 # every sigma the run had before
    worst = np.sqrt(np.max(s[before, 0] ** 2 - a[before, 0] ** 2))
    np.testing.assert_allclose(c[soon], worst, rtol=1e-12)
    assert np.median(c[soon]) < 0.2                                  # the old regime's size ...
    mix = (made >= start + lead + 0.2) & (made < start + 0.6)
    assert np.median(np.sqrt(np.maximum(mixed[mix, 0] ** 2 - a[mix, 0] ** 2, 0))) < 0.9 * np.median(c[mix])


def _block_quantiles_reference(values, start, stop, q, min_values):
    """Hyndman and Fan's type 7 (numpy's default) from its definition: the finite values of the
    rows ``a .. b - 1`` sorted, linearly interpolated at the position ``(n - 1) q``."""
    out = []
    for a, b in zip(start, stop):
        v = sorted(float(x) for r in range(max(a, 0), min(max(b, 0), len(values))) for x in values[r]
                   if np.isfinite(x))
        if len(v) < max(min_values, 1):
            out.append(np.nan)
            continue
        h = (len(v) - 1) * q
        lo = int(np.floor(h))
        out.append(v[lo] + (h - lo) * (v[min(lo + 1, len(v) - 1)] - v[lo]))
    return np.array(out)


def test_block_quantiles_are_numpys_quantiles(monkeypatch):
    """The windows' quantiles (compiled, and the numpy path without numba) equal np.quantile of
    the windows' finite values exactly: NaN and inf left out, windows too small NaN, empty and
    reversed windows, one or two values, the quantiles 0 and 1."""
    from estimator.run import calibration

    rng = np.random.default_rng(3)
    values = rng.standard_t(3, (300, 7))
    values[rng.random(values.shape) < 0.4] = np.nan
    values[rng.random(values.shape) < 0.02] = np.inf
    values[5:40] = np.nan                                        # a stretch with nothing finite
    start = np.concatenate([rng.integers(-5, 300, 200), [0, 10, 50, 50, 299]])
    stop = np.concatenate([start[:200] + rng.integers(-3, 80, 200), [300, 12, 50, 49, 300]])
    for q in (0.0, ONE_SIGMA, 0.5, 1.0):
        for min_values in (0, 1, 2, MIN_VALUES):
            want = _block_quantiles_reference(values, start, stop, q, min_values)
            got = calibration.block_quantiles(values, start, stop, q, min_values)
            np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
            np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-15)
            assert np.isnan(want).any() and np.isfinite(want).any()
    compiled = calibration.block_quantiles(values, start, stop, ONE_SIGMA, MIN_VALUES)
    for i in np.flatnonzero(np.isfinite(compiled))[:60]:      # and numpy's own numbers, to the last bit
        w = values[max(start[i], 0):max(stop[i], 0)]
        assert compiled[i] == np.quantile(w[np.isfinite(w)], ONE_SIGMA)
    monkeypatch.setattr(calibration, "HAVE_NUMBA", False)
    np.testing.assert_array_equal(calibration.block_quantiles(values, start, stop, ONE_SIGMA, MIN_VALUES), compiled)


def test_the_scale_without_numba_is_the_same(monkeypatch):
    """innovation_scale and ahead_std on the numpy path (no numba) equal the compiled path's."""
    from estimator.run import calibration

    t, measured, prior, sigma, used = _errors(1.3, F=600)
    ahead = prior[None] + 0.1
    args = (t, [0.0, 0.5], measured, np.stack([prior, ahead[0]]), sigma, used, np.ones(20, bool))
    s, a = innovation_scale(t, measured, prior, sigma, used), ahead_std(*args, regime_starts=[2.0])
    monkeypatch.setattr(calibration, "HAVE_NUMBA", False)
    np.testing.assert_array_equal(innovation_scale(t, measured, prior, sigma, used), s)
    np.testing.assert_array_equal(ahead_std(*args, regime_starts=[2.0]), a)
