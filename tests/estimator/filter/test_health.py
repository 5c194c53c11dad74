"""The health monitor (estimator/health.py) and what a run does on a divergence."""

import numpy as np
import pytest

from estimator.filter.health import DIVERGED_MM, NIS_LIMIT, WARNED, WINDOW_S, HealthMonitor
from tests.estimator.run.test_filter_run import _burst_run, _single_mode_config


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_health_monitor_reports_a_burst_and_can_reset_or_stop(backend):
    from estimator.filter.health import RESET, WARNED, Diverged

    warned, t, u = _burst_run("warn", backend)
    assert warned.health_events, "the burst was not noticed"
    k0 = warned.health_events[0][0]
    assert 4.0 <= t[k0] <= 5.5                                   # noticed during the burst, not before
    assert np.all(warned.health[t < 4] == 0) and (warned.health[(t >= 4) & (t < 5.5)] == WARNED).any()
    reset, _, _ = _burst_run("reset", backend)
    assert (reset.health == RESET).any() and np.all(np.isfinite(reset.posterior_mm))
    late = t > 8
    held = [6, 7]
    assert np.abs(reset.posterior_mm[late][:, held] - u[late][:, held]).mean() < 0.5
    with pytest.raises(Diverged, match=r"frame \d+ .*diverged.*innovations"):
        _burst_run("stop", backend)


def test_on_divergence_is_checked():
    with pytest.raises(ValueError, match="on_divergence"):
        _single_mode_config(on_divergence="ignore")


def test_the_monitor_flags_by_its_documented_rules_and_counts_an_episode_once():
    """NIS per measurement averaged over the last WINDOW_S: flagged just above NIS_LIMIT (not just
    below), not before half a window of data; a deflection beyond DIVERGED_MM and a non-finite
    state are flagged at once; a run of flagged frames is one event."""
    dt, m = 1 / 72, 10
    F = 400
    mon = HealthMonitor(F)
    k = 0
    for k in range(int(0.4 * WINDOW_S / dt)):                    # less than half a window: never flagged
        assert mon.check(k, k * dt, 100.0 * m, m, 1.0, True) is None
    mon.restart()
    below = HealthMonitor(F)
    above = HealthMonitor(F)
    flagged = []
    for k in range(200):
        assert below.check(k, k * dt, 0.99 * NIS_LIMIT * m, m, 1.0, True) is None
        flagged.append(above.check(k, k * dt, 1.01 * NIS_LIMIT * m, m, 1.0, True))
    first = next(i for i, r in enumerate(flagged) if r is not None)
    assert first * dt >= 0.5 * WINDOW_S - dt and all(r is not None for r in flagged[first:])
    assert len(above.events) == 1 and above.events[0][0] == first and above.codes[first] == WARNED
    assert "5 times larger" in flagged[-1]                      # sqrt(25.25) ~ 5
    mon2 = HealthMonitor(F)
    assert "reaches" in mon2.check(0, 0.0, np.nan, 0, 1.01 * DIVERGED_MM, True)
    assert "not finite" in mon2.check(1, dt, np.nan, 0, 0.0, False)
    assert len(mon2.events) == 1                                 # one episode
    assert mon2.check(2, 2 * dt, np.nan, 0, 0.0, True) is None
    assert "reaches" in mon2.check(3, 3 * dt, np.nan, 0, 2 * DIVERGED_MM, True) and len(mon2.events) == 2



def test_check_frames_is_check_frame_by_frame():
    """The chunk's vectorised check gives what checking its frames one by one gives (the first
    diverged frame and reason, the codes, the events and the window carried into the next
    chunk), on random runs with NaN innovations, frames with no measurement, innovation bursts,
    non-finite states and runaway deflections, split into chunks at random."""
    from estimator.filter.health import HealthMonitor

    rng = np.random.default_rng(7)
    for trial in range(60):
        F = int(rng.integers(5, 400))
        t = np.cumsum(rng.uniform(0.005, 0.03, F))
        nis = rng.chisquare(3, F) * np.where(rng.uniform(size=F) < 0.1, rng.uniform(1, 300), 1.0)
        nis[rng.uniform(size=F) < 0.05] = np.nan
        m = rng.integers(0, 6, F)
        post = rng.normal(0, 5, F)
        post[rng.uniform(size=F) < 0.01] = 2e3
        finite = rng.uniform(size=F) > 0.01
        if trial % 3 == 0:                                      # clean runs: the vectorised path
            nis, post, finite = rng.chisquare(3, F), rng.normal(0, 5, F), np.ones(F, bool)
        ref, chunked = HealthMonitor(F), HealthMonitor(F)
        expect = [ref.check(k, t[k], nis[k], int(m[k]), abs(post[k]), bool(finite[k])) for k in range(F)]
        cuts = np.unique(np.concatenate([[0, F], rng.integers(0, F, 4)]))
        for a, b in zip(cuts[:-1], cuts[1:]):
            first = chunked.check_frames(int(a), t[a:b], nis[a:b], m[a:b], np.abs(post[a:b]), finite[a:b])
            firsts = [(k, r) for k, r in enumerate(expect[a:b], start=int(a)) if r is not None]
            assert first == (firsts[0] if firsts else None)       # the window carried across chunks
        np.testing.assert_array_equal(chunked.codes, ref.codes)
        assert chunked.events == ref.events
