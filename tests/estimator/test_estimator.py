"""The estimator against filterpy, an analytic membrane, and bad input."""

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.stats import multivariate_normal

from estimator import MembraneConfig, MembraneEstimator, choose_measurement_markers, preset


def _markers(n, a=60.0, seed=0):
    rng = np.random.default_rng(seed)
    return a * np.sqrt(rng.uniform(0.01, 0.85, n)), rng.uniform(-np.pi, np.pi, n)


def _paper(n=40, n_meas=30, **kw):
    r, phi = _markers(n)
    return preset("paper", marker_r_mm=r, marker_phi=phi, measurement=choose_measurement_markers(n, n_meas, 0), **kw)


@pytest.mark.parametrize("method", ["augmented", "setpoint"])
def test_filter_matches_filterpy_step_by_step(method):
    """Same masked data, including frames with no measurement, irregular steps: agreement 1e-9."""
    cfg = _paper(method=method, sigma_w=3.0, sigma_theta=2.0)
    est = MembraneEstimator(cfg)
    nf, nb = est.P.shape[0], 2 * est.n_ef
    kf = KalmanFilter(dim_x=nf, dim_z=cfg.n_cp)
    kf.x, kf.P = est.x[:nf].reshape(-1, 1).copy(), est.P.copy()
    rng = np.random.default_rng(7)
    t = 0.0
    H_full = np.hstack([est.H, np.zeros((est.H.shape[0], nf - est.n_ef))])
    for k in range(120):
        if k:
            t += rng.choice([1 / 72, 1 / 72, 2 / 72, 0.031])
        u = 5 * np.sin(4.1 * t) * (1 - (np.asarray(cfg.marker_r_mm)[list(cfg.measurement)] / 60) ** 2)
        u = u + rng.normal(0, 0.3, u.size)
        mask = rng.uniform(size=u.size) < 0.5
        if 40 <= k < 55:
            mask[:] = False
        if k:
            Phi, Q = est.dynamics.discretize(t - est.t)
            kf.F, kf.Q = Phi[:nf, :nf], Q[:nf, :nf]
            if method == "setpoint":  # the fitted excitation enters as a known input
                kf.B = Phi[:nb, nb:]
                kf.predict(u=est.x[nb:].reshape(-1, 1))
            else:
                kf.predict()
        prior_mean = est.estimate(t)
        report = est.update(u, mask, t)
        if mask.any():
            kf.update(u[mask].reshape(-1, 1), R=cfg.sigma_v_mm**2 * np.eye(mask.sum()), H=H_full[mask])
            assert report.log_likelihood == pytest.approx(
                multivariate_normal(np.zeros(mask.sum()), kf.S).logpdf(kf.y.ravel()), rel=1e-9
            )
        np.testing.assert_allclose(est.x[:nf], kf.x.ravel(), rtol=1e-9, atol=1e-9 * np.abs(kf.x).max())
        np.testing.assert_allclose(est.P, kf.P, rtol=1e-9, atol=1e-9 * np.abs(kf.P).max())
        assert report.n_used == mask.sum()
        assert prior_mean.shape == (cfg.n_markers,)


def _analytic_membrane(cfg, theta, t, r, phi, est):
    """Steady state of one eigenmode driven by p(t) = sum theta Fourier terms (closed form)."""
    k = est.basis.k[0]
    shape = est.basis.values(r, phi)[:, 0]
    c, a, b = theta[0], theta[1::2], theta[2::2]
    alpha = np.full_like(t, c / (cfg.mu * k**2))
    for j, (aj, bj) in enumerate(zip(a, b), start=1):
        w = j * cfg.omega
        H = 1.0 / (cfg.mu * k**2 - cfg.rho * w**2 + 1j * cfg.d * w)
        alpha += np.real((aj - 1j * bj) * H * np.exp(1j * w * t))
    return alpha[:, None] * shape[None, :]


@pytest.mark.parametrize("method, sigma_w, mean_tol, max_tol", [("augmented", 0.05, 0.08, 0.5), ("setpoint", 2.0, 0.7, 6.0)])
def test_reconstructs_an_analytic_single_mode_membrane(method, sigma_w, mean_tol, max_tol):
    """Truth from the closed-form forced response of the fundamental mode (independent of the
    filter's discretisation); about half of the markers missing each frame and 0.4 s with none.

    The tolerances differ because the methods do: the setpoint fit differentiates the
    posterior velocity at 72 fps, and its Fourier fit is pulled towards the truth only by
    the share of each correction that the filter puts into the acceleration. It needs a
    larger sigma_w and stays about ten times less accurate (benchmarks/estimator_speed.py).
    """
    r, phi = _markers(40, seed=2)
    meas = choose_measurement_markers(40, 30, seed=1)
    held = np.setdiff1d(np.arange(40), meas)
    cfg = preset("paper", marker_r_mm=r, marker_phi=phi, measurement=meas, excitation="modes", n_te=1,
                 n_tp=3, method=method, sigma_w=sigma_w, sigma_theta=0.05, sigma_v_mm=0.2)
    est = MembraneEstimator(cfg)
    theta = np.array([4.0, 10.0, -3.0, 4.0, 2.0, -1.5, 1.0])  # c, a1, b1, a2, b2, a3, b3
    t = np.arange(0, 16, 1 / 72)
    truth = _analytic_membrane(cfg, theta, t, r, phi, est)
    rng = np.random.default_rng(0)
    prior = np.empty_like(truth)
    gap = (t > 12.0) & (t < 12.4)
    for k in range(t.size):
        prior[k] = est.estimate(t[k])
        mask = (rng.uniform(size=30) < 0.5) & ~gap[k]
        est.update(truth[k, meas] + rng.normal(0, 0.2, 30), mask, t[k])
    late = t > 8
    err = np.abs(prior[late][:, held] - truth[late][:, held])
    assert np.abs(truth).max() > 20
    assert err.mean() < mean_tol
    assert err.max() < max_tol  # includes the 0.4 s without data
    mean, std = est.deflection(r[held], phi[held])
    np.testing.assert_allclose(mean, truth[-1, held], atol=3 * mean_tol)
    assert np.all(std > 0)
    if method == "augmented":  # exact model: the Fourier coefficients themselves are recovered
        np.testing.assert_allclose(est.fourier_coefficients()[0], theta, atol=0.1)
        assert np.all(std < 0.2)


def test_rim_deflection_is_zero_with_zero_std():
    est = MembraneEstimator(_paper())
    est.update(np.ones(30), None, 0.0)
    mean, std = est.deflection([60.0, 60.0], [0.3, 2.0])
    np.testing.assert_allclose(mean, 0.0, atol=1e-12)
    np.testing.assert_allclose(std, 0.0, atol=1e-12)
    xy, faces, m, s = est.mesh(5, 12, t=0.1)
    assert xy.shape == (61, 2) and faces.shape == (12 * 9, 3) and m.shape == s.shape == (61,)


def test_chi_square_gate_rejects_and_reports_an_outlier():
    cfg = _paper(gate_probability=0.999)
    est = MembraneEstimator(cfg)
    rng = np.random.default_rng(0)
    for k in range(100):
        est.update(rng.normal(0, 0.3, 30), None, k / 72)
    u = rng.normal(0, 0.3, 30)
    u[4] = 25.0  # a wrong association
    report = est.update(u, None, 100 / 72)
    assert report.rejected[4] and report.rejected.sum() == 1
    assert not report.used[4] and report.n_used == 29
    ungated = MembraneEstimator(cfg.replace(gate_probability=None))
    assert ungated.update(u, None, 0.0).rejected.sum() == 0


def test_nan_counts_as_missing():
    est = MembraneEstimator(_paper())
    u = np.zeros(30)
    u[[2, 5]] = np.nan
    mask = np.ones(30, bool)
    mask[5] = False
    report = est.update(u, mask, 0.0)
    assert report.n_nan == 1 and report.n_used == 28 and not report.used[2]
    report = est.update(np.full(30, np.nan), None, 0.1)
    assert report.n_used == 0 and report.log_likelihood == 0.0 and est.n_nan == 31


@pytest.mark.parametrize(
    "field, value, match",
    [("M", 0, "M must be"), ("N", -1, "N must be"), ("mu", 0.0, "mu must be"), ("rho", -1.0, "rho must be"),
     ("d", -0.1, "d must be"), ("omega", 0.0, "omega must be"), ("sigma_v_mm", 0.0, "sigma_v_mm"),
     ("method", "ekf", "method must be"), ("n_tp", -1, "n_tp"), ("mu", float("nan"), "mu must be"),
     ("window_s", 0.5, "window_s"), ("gate_probability", 1.0, "gate_probability"),
     ("setpoint_warmup_periods", -1.0, "setpoint_warmup_periods")],
)
def test_bad_parameters_name_themselves(field, value, match):
    with pytest.raises(ValueError, match=match):
        _paper(**{field: value})


def test_bad_markers_and_shapes():
    with pytest.raises(ValueError, match=r"markers \[1\].*outside"):
        MembraneConfig(marker_r_mm=[10.0, 60.0], marker_phi=[0.0, 1.0])
    with pytest.raises(ValueError, match="marker_phi has 1"):
        MembraneConfig(marker_r_mm=[10.0, 20.0], marker_phi=[0.0])
    with pytest.raises(ValueError, match="measurement: indices"):
        MembraneConfig(marker_r_mm=[10.0, 20.0], marker_phi=[0.0, 1.0], measurement=[0, 2])
    with pytest.raises(ValueError, match="at least 21 collocation points"):
        MembraneEstimator(_paper(n=40, n_meas=12))
    est = MembraneEstimator(_paper())
    with pytest.raises(ValueError, match=r"u must have shape \(30,\)"):
        est.update(np.zeros(29), None, 0.0)
    with pytest.raises(ValueError, match=r"mask must have shape \(30,\)"):
        est.update(np.zeros(30), np.ones(3, bool), 0.0)
    est.update(np.zeros(30), None, 1.0)
    with pytest.raises(ValueError, match="must not go backwards"):
        est.update(np.zeros(30), None, 0.5)
    with pytest.raises(ValueError, match="must not go backwards"):
        est.estimate(0.9)
