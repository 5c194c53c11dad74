"""A whole run: the horizon rule by brute force, predictions ahead against scipy's expm."""

import numpy as np
import pytest

from estimator import MembraneConfig, ModalBasis, lead_source_frames, run_filter


def test_lead_source_frames_by_brute_force():
    t = np.cumsum(np.random.default_rng(0).choice([1 / 72, 2 / 72, 0.05], 200))
    for h in (0.0, 1 / 72, 0.1, 0.37):
        j = lead_source_frames(t, h)
        for k in range(t.size):
            earlier = [i for i in range(t.size) if t[i] <= t[k] - h + 1e-9]
            assert j[k] == (earlier[-1] if earlier else -1)


def _single_mode_config(**kw):
    rng = np.random.default_rng(2)
    n = 8
    return MembraneConfig(marker_r_mm=60 * np.sqrt(rng.uniform(0.02, 0.8, n)), marker_phi=rng.uniform(-3, 3, n),
                          measurement=tuple(range(6)), M=1, N=0, n_tp=2, excitation="modes", **kw)


def test_run_needs_one_source_of_measurements():
    cfg = _single_mode_config()
    with pytest.raises(ValueError, match="either"):
        run_filter(cfg, np.arange(3.0), horizons_s=(0.05, 0.1, 0.2))
    with pytest.raises(ValueError, match=r"expected \(F=3, n_markers=8\)"):
        run_filter(cfg, np.arange(3.0), np.zeros((3, 7)), horizons_s=(0.05, 0.1, 0.2))


@pytest.mark.parametrize("pause_s", [30.0, 3600.0])
def test_a_long_pause_starts_the_filter_afresh(pause_s):
    """A closed-form single-mode motion with a pause in the timestamps: the filter re-initialises
    (wide prior, no prediction across the pause), recovers the motion after it, and the compiled
    and numpy paths agree."""
    cfg = _single_mode_config(omega=2 * np.pi * 0.653, sigma_v_mm=0.05)
    t = np.arange(0, 8, 1 / 72)
    t[t >= 4] += pause_s
    shape = ModalBasis(1, 0, 60.0).values(cfg.marker_r_mm, cfg.marker_phi)[:, 0]
    u = 4 * np.sin(2 * np.pi * 0.653 * t)[:, None] * shape[None, :]
    runs = [run_filter(cfg, t, u, horizons_s=(0.1,), backend=b) for b in ("numba", "numpy")]
    k = int(np.searchsorted(t, 4.0 + pause_s))
    for r in runs:
        assert r.gaps == (pytest.approx(t[k - 1]),)
        assert np.all(np.isfinite(r.posterior_mm)) and np.all(np.isfinite(r.prior_std_mm))
        # the prior of the first frame after the pause is the wide one, not a prediction across it
        assert r.prior_std_mm[k].min() > 5 * r.prior_std_mm[k - 1].max()
        # nothing is predicted across the pause; after it the motion is recovered
        assert np.all(np.isnan(r.ahead_mm[0, k:k + 7])) and np.all(np.isfinite(r.ahead_mm[0, k + 8:]))
        late = slice(k + 72, None)
        held = [6, 7]
        assert np.abs(r.posterior_mm[late][:, held] - u[late][:, held]).mean() < 0.1
    np.testing.assert_allclose(runs[0].posterior_mm, runs[1].posterior_mm, atol=1e-8)


def test_max_gap_must_be_positive():
    with pytest.raises(ValueError, match="max_gap_s"):
        _single_mode_config(max_gap_s=0.0)


def _burst_run(action, backend):
    cfg = _single_mode_config(omega=2 * np.pi * 0.653, sigma_v_mm=0.05, on_divergence=action)
    t = np.arange(0, 10, 1 / 72)
    shape = ModalBasis(1, 0, 60.0).values(cfg.marker_r_mm, cfg.marker_phi)[:, 0]
    u = 4 * np.sin(2 * np.pi * 0.653 * t)[:, None] * shape[None, :]
    burst = (t >= 4) & (t < 5.5)
    u[burst] += np.random.default_rng(0).normal(0, 30.0, u[burst].shape)     # 1.5 s of wild measurements
    return run_filter(cfg, t, u, horizons_s=(0.1,), backend=backend), t, u
