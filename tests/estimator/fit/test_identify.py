"""Identification (estimator/identify.py) on data drawn from the estimator's own model with known,
randomly drawn parameters (estimator/simulate.py): the reference is the truth they were drawn with."""

import numpy as np
import pytest

from estimator import MembraneConfig, ModelParams
from estimator.fit.identify import fit
from estimator.model.simulate import sample_model

FREE = ("mu", "d", "sigma_w", "sigma_v_mm", "omega")


def _problem(seed, F=720, n=16):
    """Random markers and parameters (material and noise a factor ~2.7 either side of the defaults,
    a heart rate of 0.8-1.5 Hz), 50 % of the measurements missing; the fit starts a random factor
    of up to 2 away from the truth, the frequency from the spectrum (``acquire_s``)."""
    rng = np.random.default_rng(100 + seed)
    r = 60 * np.sqrt(rng.uniform(0.02, 0.8, n))
    phi = rng.uniform(-np.pi, np.pi, n)
    truth = ModelParams(M=1, N=1, n_tp=2, n_te=1, frequency="fixed", acquire_s=None,
                        omega=2 * np.pi * rng.uniform(0.8, 1.5), mu=950 * np.exp(rng.uniform(-0.7, 0.7)),
                        d=0.1 * np.exp(rng.uniform(-1, 1)), sigma_w=0.5 * np.exp(rng.uniform(-1, 1)),
                        sigma_v_mm=rng.uniform(0.05, 0.3))

    def build(m):
        return MembraneConfig.from_model(m, marker_r_mm=r, marker_phi=phi, radius_mm=60.0, measurement=tuple(range(n)))

    t = np.arange(F) / 72
    measured, clean = sample_model(build(truth), t, rng=rng, missing=0.5)
    start = truth.replace(acquire_s=6.0, **{k: getattr(truth, k) * np.exp(rng.uniform(-0.7, 0.7))
                                            for k in FREE if k != "omega"})
    return truth, start, build, t, measured, clean


@pytest.mark.slow
def test_fit_recovers_drawn_parameters_within_standard_errors():
    """20 seeds x 5 parameters: the truth lies within 2 reported standard errors (a 95 % interval)
    in >= 90 % of the cases, and within 1 in about 68 % (the errors are neither too small nor too large)."""
    z = []
    for seed in range(20):
        truth, start, build, t, measured, _ = _problem(seed)
        res = fit(start, build, t, measured, free=FREE, n_design=4, n_local=1)
        assert not res.interrupted and set(res.values) == set(FREE)
        for k in FREE:
            se = res.std_errors[k]
            assert np.isfinite(se) and se > 0, (seed, k, res.warnings)
            z.append((res.values[k] - getattr(truth, k)) / se)
    z = np.abs(np.array(z))
    assert np.mean(z < 2) >= 0.90, np.round(z, 1)
    assert 0.55 <= np.mean(z < 1) <= 0.82, np.round(z, 1)


def test_fit_keeps_the_held_out_span_out_and_reports_bic():
    truth, start, build, t, measured, _ = _problem(3)
    res = fit(start, build, t, measured, free=("mu", "d"), train_until=6.0, n_design=2, n_local=1)
    train = t < 6.0
    assert res.n_observations == int(np.isfinite(measured[train]).sum())
    assert res.held_out_log_likelihood is not None and np.isfinite(res.held_out_log_likelihood)
    k = 2
    assert res.bic == pytest.approx(k * np.log(res.n_observations) - 2 * res.log_likelihood)
    assert res.aic == pytest.approx(2 * k - 2 * res.log_likelihood)
    # the changed measurements after 6 s cannot move the fit
    other = measured.copy()
    other[~train] = 0.0
    res2 = fit(start, build, t, other, free=("mu", "d"), train_until=6.0, n_design=2, n_local=1)
    assert res2.values == res.values


def test_fit_rejects_unknown_and_repeated_parameters():
    truth, start, build, t, measured, _ = _problem(0, F=100)
    with pytest.raises(ValueError, match="cannot fit"):
        fit(start, build, t, measured, free=("mu", "colour"))
    with pytest.raises(ValueError, match="repeat"):
        fit(start, build, t, measured, free=("mu", "mu"))
    with pytest.raises(ValueError, match="leaves"):
        fit(start, build, t, measured, free=("mu",), train_until=0.05)


def test_rho_with_mu_is_flagged_as_not_identifiable():
    truth, start, build, t, measured, _ = _problem(1, F=360)
    """With rho free, only the ratios are identifiable: the log-parameters' correlations show it,
    and the ratios are recovered though the parameters are not."""
    free = ("mu", "d", "sigma_w", "rho")
    res = fit(start, build, t, measured, free=free, n_design=2, n_local=1)
    i, j = free.index("mu"), free.index("rho")
    assert abs(res.correlations[i, j]) > 0.95
    assert any("rho and mu are strongly correlated" in w for w in res.warnings)
    assert res.std_errors["rho"] / res.values["rho"] > 0.1            # rho alone: poorly determined
    ratio = res.values["mu"] / res.values["rho"]
    assert abs(ratio / (truth.mu / truth.rho) - 1) < 0.05            # mu / rho: well determined


def test_marker_folds_partition_and_leave_enough_markers():
    from estimator.fit.identify import marker_folds

    folds = marker_folds(range(30), 3, need=21)
    assert sorted(m for f in folds for m in f) == list(range(30))
    assert all(30 - len(f) >= 21 for f in folds) and len(folds) == 4
    with pytest.raises(ValueError, match="needs more than 21"):
        marker_folds(range(21), 3, need=21)


def test_held_out_log_score_is_the_gaussian_log_density_of_left_out_markers():
    from scipy.stats import norm

    from estimator import run_filter
    from estimator.fit.identify import held_out_log_score, marker_folds

    truth, _, build, t, measured, _ = _problem(2, F=200)
    cfg = build(truth)
    score, n = held_out_log_score(cfg, t, measured, 3)
    ref, n_ref = 0.0, 0
    for fold in marker_folds(cfg.measurement, 3, cfg.n_ef):
        run = run_filter(cfg.replace(measurement=tuple(m for m in cfg.measurement if m not in fold)), t, measured, horizons_s=(0.05, 0.1, 0.2))
        for m in fold:
            ok = np.isfinite(measured[:, m])
            sd = np.sqrt(run.prior_std_mm[ok, m] ** 2 + truth.sigma_v_mm**2)
            ref += norm.logpdf(measured[ok, m], run.prior_mm[ok, m], sd).sum()
            n_ref += int(ok.sum())
    assert n == n_ref == int(np.isfinite(measured).sum())
    assert score == pytest.approx(ref, rel=1e-12)
