"""The compiled structured kernel against the numpy path and filterpy, on the same data."""

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from estimator import MembraneEstimator, choose_measurement_markers, preset
from estimator.filter import kernel

pytestmark = pytest.mark.skipif(not kernel.HAVE_NUMBA, reason="numba is not installed: the numpy path runs alone")


def _scenario(seed=0, F=400, method="augmented", **kw):
    rng = np.random.default_rng(seed)
    n = 40
    r, phi = 60 * np.sqrt(rng.uniform(0.01, 0.85, n)), rng.uniform(-np.pi, np.pi, n)
    cfg = preset("paper", marker_r_mm=r, marker_phi=phi, measurement=choose_measurement_markers(n, 30, seed),
                 method=method, **kw)
    t = np.cumsum(rng.choice([1 / 72, 1 / 72, 1 / 72, 2 / 72], F))
    shape = (1 - (r / 60) ** 2)
    u = 6 * np.sin(2 * np.pi * 0.653 * t)[:, None] * shape[None, :] + rng.normal(0, 0.3, (F, n))
    u[rng.uniform(size=u.shape) < 0.5] = np.nan
    u[150:190] = np.nan                                        # half a second without any measurement
    return cfg, t, u


def test_kernel_steps_against_filterpy():
    """predict and update of the kernel, step by step, against filterpy's KalmanFilter with the dense
    transition: the kernel's block structure and symmetric update lose nothing (1e-9)."""
    cfg, t, u = _scenario(seed=3, F=200, sigma_w=3.0, sigma_theta=2.0)
    est = MembraneEstimator(cfg, backend="numba")
    n = est.P.shape[0]
    kf = KalmanFilter(dim_x=n, dim_z=cfg.n_cp)
    kf.x, kf.P = est.x.reshape(-1, 1).copy(), est.P.copy()
    H = np.hstack([est.H, np.zeros((cfg.n_cp, n - est.n_ef))])
    meas = list(cfg.measurement)
    for k in range(t.size):
        if k:
            Phi, Q = est.dynamics.discretize(t[k] - t[k - 1])
            kf.predict(F=Phi, Q=Q)
        prior, prior_std = est.estimate(t[k], return_std=True)
        np.testing.assert_allclose(prior, est.H_markers @ kf.x.ravel()[: est.n_ef], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(prior_std**2, np.einsum("ij,jk,ik->i", est.H_markers, kf.P[: est.n_ef, : est.n_ef],
                                                           est.H_markers), rtol=1e-9)
        z = u[k, meas]
        est.update(z, None, t[k])
        ok = np.isfinite(z)
        if ok.any():
            kf.update(z[ok].reshape(-1, 1), R=cfg.sigma_v_mm**2 * np.eye(ok.sum()), H=H[ok])
        np.testing.assert_allclose(est.x, kf.x.ravel(), rtol=1e-9, atol=1e-9 * np.abs(kf.x).max())
        np.testing.assert_allclose(est.P, kf.P, rtol=1e-9, atol=1e-9 * np.abs(kf.P).max())
        assert np.array_equal(est.P, est.P.T)                 # exactly symmetric


def test_positive_definiteness_lost_is_a_clear_error():
    """A covariance that is not positive (a numerical breakdown) makes S indefinite: the kernel
    says so (m = -1) and the estimator raises a clear LinAlgError, for both paths."""
    cfg, t, u = _scenario(F=5)
    for backend in ("numba", "numpy"):
        est = MembraneEstimator(cfg, backend=backend)
        est.update(np.zeros(cfg.n_cp), None, 0.0)
        est.P = -np.eye(est.P.shape[0])
        with pytest.raises(np.linalg.LinAlgError, match="not positive definite"):
            est.update(np.zeros(cfg.n_cp), None, 1 / 72)


def test_huge_noise_levels_keep_an_accurate_transition():
    """sigma_w = 1e9 once took Van Loan's scaling with it and Phi lost six digits; Phi is its own
    expm now (against scipy's expm of the generator)."""
    from scipy.linalg import expm

    cfg, _, _ = _scenario(sigma_w=1e9)
    est = MembraneEstimator(cfg)
    Phi, _ = est.dynamics.discretize(1 / 72)
    dt = est.dynamics.key(1 / 72) * 1e-12                    # the step as cached, to 1 ps
    # Phi is in closed form (estimator.model.dynamics.ClosedFormTransition), which leaves out the
    # collocation's round-off coupling of the modes (1e-11 of A_r): 1e-14 in Phi
    np.testing.assert_allclose(Phi, expm(est.dynamics.A_c * dt), rtol=1e-12, atol=1e-13)
    from estimator.model.blocks import structure

    structure(Phi, 2 * est.n_ef)
