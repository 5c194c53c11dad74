"""The health monitor (estimator/health.py) and what a run does on a divergence."""

import numpy as np
import pytest

from estimator.health import DIVERGED_MM, NIS_LIMIT, WARNED, WINDOW_S, HealthMonitor

from .test_run import _burst_run, _single_mode_config


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_health_monitor_reports_a_burst_and_can_reset_or_stop(backend):
    from estimator.health import RESET, WARNED, Diverged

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

