"""Online conformal calibration: the long-run coverage ACI guarantees whatever the errors' law
(Gibbs and Candès 2021, Proposition 4.1: |mean miss - alpha| <= (1 + gamma) / (gamma T)), on heavy
tails and on errors whose scale drifts, and the half-width against numpy's quantile where alpha
has not moved."""

import numpy as np
import pytest

from estimator.run.conformal import GAMMA, aci_halfwidths, conformal_halfwidths, run_intervals


def _misses(scores, source, q):
    ok = (source >= 0) & np.isfinite(q[np.maximum(source, 0)])
    rows = np.flatnonzero(ok)
    s = scores[rows]
    miss = s > q[source[rows]][:, None]
    return miss[np.isfinite(s)].mean(), rows.size


@pytest.mark.parametrize("law", ["laplace", "drifting"])
@pytest.mark.parametrize("level", [0.68, 0.95])
def test_the_long_run_coverage_is_the_level(law, level):
    rng = np.random.default_rng(1)
    F, C = 20_000, 1
    if law == "laplace":
        scores = np.abs(rng.laplace(0, 1.0, (F, C)))
    else:                                  # the scale grows tenfold over the run, heavy tails
        scores = np.abs(rng.standard_t(3, (F, C))) * np.linspace(0.1, 1.0, F)[:, None]
    source = np.arange(F) - 1
    q = aci_halfwidths(scores, source, level, window=360)
    miss, T = _misses(scores, source, q)
    assert abs(miss - (1 - level)) <= (1 + GAMMA) / (GAMMA * T) + 1e-12
    assert abs(miss - (1 - level)) < 0.02


def test_with_alpha_unmoved_the_halfwidth_is_numpys_quantile():
    rng = np.random.default_rng(2)
    scores = np.abs(rng.normal(size=(400, 3)))
    q = aci_halfwidths(scores, np.full(400, -1), 0.68, window=100, block=1)   # no scores come back: alpha fixed
    for i in (120, 250, 399):
        want = np.quantile(scores[i - 100:i].ravel(), 0.68)
        assert q[i] == pytest.approx(want, rel=1e-12)
    assert np.isnan(q[:17]).all()                      # fewer than 50 scores known


def test_groups_and_the_fallback_of_points_never_measured():
    rng = np.random.default_rng(3)
    F, M = 3000, 6
    truth = rng.normal(size=(F, M))
    pred = truth + rng.normal(size=(F, M)) * np.array([1, 1, 1, 5, 5, 5.0])      # two error scales
    measured = truth.copy()
    measured[:, 0] = np.nan                           # a point never measured
    t = np.arange(F) / 72
    q = conformal_halfwidths(t, measured, pred, np.arange(F) - 1, [np.array([1, 2]), np.array([3, 4, 5])])
    late = slice(1000, None)
    assert np.nanmedian(q[0.68][late, 3]) > 3 * np.nanmedian(q[0.68][late, 1])   # each group its own
    np.testing.assert_array_equal(q[0.68][:, 0], q[0.68][:, 1])                  # the fallback: group 0's
    err = np.abs(truth - pred)[late, 1:]
    cov = (err <= q[0.95][late, 1:]).mean()
    assert 0.93 <= cov <= 0.97


def test_a_runs_intervals_have_the_specs_keys_and_shapes():
    rng = np.random.default_rng(4)
    F, M, H = 600, 5, 2
    t = np.arange(F) / 72
    measured = rng.normal(size=(F, M))
    prior = measured + rng.normal(0, 0.1, (F, M))
    ahead = measured[None] + rng.normal(0, 0.3, (H, F, M))
    pos = rng.normal(size=(F, M, 3))
    out = run_intervals(t, (0.05, 0.1), measured, prior, ahead, (0, 1, 2), measured_positions=pos,
                        position_prior=pos + 0.1, position_ahead=np.broadcast_to(pos, (H, F, M, 3)) + 0.2)
    assert set(out) == {f"{a}_q{lv}_mm" for a in ("prior", "ahead", "position_prior", "position_ahead")
                        for lv in (68, 95)}
    assert out["prior_q68_mm"].shape == (F, M) and out["ahead_q95_mm"].shape == (H, F, M)
    assert out["position_ahead_q68_mm"].shape == (H, F, M)
    late = slice(200, None)
    assert np.all(out["prior_q95_mm"][late] >= out["prior_q68_mm"][late])
    np.testing.assert_allclose(np.nanmedian(out["position_prior_q68_mm"][late]), np.sqrt(3) * 0.1, rtol=0.05)


def test_a_markers_persistent_offset_in_its_measurements_is_taken_out():
    """Measured values that sit a fixed 0.4 mm off each marker's truth (a vision bias): without the
    posterior the intervals cover the truth far more often than they claim; with it (here the truth
    itself stands for the posterior) as often as they claim."""
    from estimator.run.conformal import persistent_offset

    rng = np.random.default_rng(5)
    F, M = 4000, 8
    t = np.arange(F) / 72
    truth = np.sin(2 * np.pi * 1.1 * t)[:, None] * rng.uniform(1, 3, M)
    measured = truth + rng.choice([-0.4, 0.4], M) + rng.normal(0, 0.01, (F, M))
    prior = truth + rng.laplace(0, 0.1, (F, M))
    late = slice(1000, None)
    for posterior, lo, hi in ((None, 0.95, 1.0), (truth, 0.64, 0.72)):
        q = run_intervals(t, (), measured, prior, np.zeros((0, F, M)), range(4), posterior=posterior)
        e = np.abs(prior - truth)[late, 4:]
        assert lo <= np.mean(e <= q["prior_q68_mm"][late, 4:]) <= hi
    off = persistent_offset(t, measured - truth)
    np.testing.assert_allclose(off[500], np.median((measured - truth)[496 - 144:496], axis=0))   # (its block: 496)
    assert np.isnan(off[0]).all()
