"""Error statistics (app/evaluation/stats.py) by hand, coverage against the normal distribution's
cdf, and the truth put beside markers against the truth it was built from."""

import numpy as np
import pytest

from app.evaluation.stats import coverage, error_stats, marker_truth


def test_error_stats_by_hand():
    pred = np.array([[1.0, 2.0], [3.0, np.nan], [0.0, 0.0]])
    ref = np.zeros((3, 2))
    s = error_stats(pred, ref, np.array([True, True]), np.array([True, True, False]))
    assert (s.mean, s.max, s.n) == (2.0, 3.0, 3) and s.rms == pytest.approx(np.sqrt(14 / 3))
    assert error_stats(pred, ref, np.array([False, False]), np.ones(3, bool)).n == 0


def test_coverage_of_gaussian_errors_is_the_normal_cdf():
    from scipy.stats import norm

    rng = np.random.default_rng(0)
    std = rng.uniform(0.5, 2.0, (4000, 5))
    pred = rng.normal(0.0, std)
    c = coverage(pred, std, np.zeros_like(pred), np.arange(5), np.ones(4000, bool))
    p1, p2 = norm.cdf(1) - norm.cdf(-1), norm.cdf(2) - norm.cdf(-2)
    se = np.sqrt(p1 * (1 - p1) / c.n)
    assert c.n == 20000 and abs(c.within_1sigma - p1) < 4 * se and abs(c.within_2sigma - p2) < 0.01
    # errors of twice the stated std: the coverage of a std half as large
    c2 = coverage(2 * pred, std, np.zeros_like(pred), np.arange(5), np.ones(4000, bool))
    assert abs(c2.within_1sigma - (norm.cdf(0.5) - norm.cdf(-0.5))) < 0.015
    # the measurement noise, when added, widens the interval: sqrt(std^2 + v)
    c3 = coverage(pred, np.zeros_like(std), np.zeros_like(pred), np.arange(5), np.ones(4000, bool),
                  extra_variance=4.0)
    assert c3.within_2sigma == pytest.approx(np.mean(np.abs(pred) <= 4.0))


def test_marker_truth_finds_each_markers_truth_and_its_deflection():
    """Truth markers in a shuffled order, one tracked marker without a truth within 3 mm: the truth
    index of each (the shuffle's inverse, -1 for the stray), its positions and its deflection
    along the frame's normal are the ones the truth was built from."""
    from types import SimpleNamespace

    from formats import MembraneFrame

    frame = MembraneFrame.from_plane([1.0, 2.0, 300.0], [0.1, 0.0, -1.0], 60.0)
    rng = np.random.default_rng(0)
    xy = rng.uniform(-30, 30, (6, 2))
    u = rng.normal(0, 2, (25, 6))
    order = rng.permutation(6)                                   # truth marker j is our marker order[j]
    truth = SimpleNamespace(membrane_center_mm=frame.center_mm, membrane_normal=frame.normal,
                            membrane_x_axis=frame.x_axis, radius_mm=frame.radius_mm, marker_xy_mm=xy[order],
                            position_mm=frame.to_world(np.broadcast_to(xy[order], (25, 6, 2)), u[:, order]))
    ours = np.vstack([xy, [[45.0, 45.0]]])                       # a seventh marker: no truth near it
    ids, pos, defl = marker_truth(frame, ours, truth)
    np.testing.assert_array_equal(ids[:6], np.argsort(order))
    assert ids[6] == -1 and np.isnan(pos[:, 6]).all() and np.isnan(defl[:, 6]).all()
    np.testing.assert_allclose(defl[:, :6], u, atol=1e-9)
    np.testing.assert_allclose(pos[:, :6], frame.to_world(np.broadcast_to(xy, (25, 6, 2)), u), atol=1e-9)
