"""The filter steps against filterpy and closed forms."""

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.stats import chi2, multivariate_normal

from estimator.filter import kalman


def _problem(seed=0, n=9, n_lead=4, m=6):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    P = A @ A.T + n * np.eye(n)
    x = rng.normal(size=n)
    H = rng.normal(size=(m, n_lead))
    z = H @ x[:n_lead] + rng.normal(0, 0.5, m)
    return x, P, H, z


def test_update_equals_filterpy_with_a_subset_of_measurements():
    x, P, H, z = _problem()
    offered = np.array([True, False, True, True, False, True])
    x1, P1, inn = kalman.update(x, P, z, H, 0.25, offered=offered)
    kf = KalmanFilter(dim_x=x.size, dim_z=offered.sum())
    kf.x, kf.P = x.reshape(-1, 1).copy(), P.copy()
    H_full = np.hstack([H, np.zeros((H.shape[0], x.size - H.shape[1]))])[offered]
    kf.update(z[offered].reshape(-1, 1), R=0.25 * np.eye(offered.sum()), H=H_full)
    np.testing.assert_allclose(x1, kf.x.ravel(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(P1, kf.P, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(inn.S, kf.S, rtol=1e-12)
    assert inn.log_likelihood == pytest.approx(multivariate_normal(np.zeros(4), kf.S).logpdf(kf.y.ravel()), rel=1e-12)
    assert inn.used.tolist() == offered.tolist() and not inn.rejected.any()


def test_update_of_the_leading_block_leaves_the_rest_of_the_mean():
    """A covariance of the leading states only (the setpoint method): the others are inputs."""
    x, P, H, z = _problem(n=9)
    x1, P1, _ = kalman.update(x, P[:6, :6], z, H, 0.25)
    np.testing.assert_array_equal(x1[6:], x[6:])
    ref, Pref, _ = kalman.update(x[:6], P[:6, :6], z, H, 0.25)
    np.testing.assert_allclose(x1[:6], ref)
    np.testing.assert_allclose(P1, Pref)


def test_gate_rejects_by_the_chi_square_quantile():
    x, P, H, z = _problem(seed=2)
    s_diag = np.einsum("ij,jk,ik->i", H, P[:4, :4], H) + 0.25
    nis = (z - H @ x[:4]) ** 2 / s_diag
    z = z.copy()
    z[1] = H[1] @ x[:4] + 10 * np.sqrt(s_diag[1])     # normalised innovation 100: far beyond the gate
    g = kalman.gate_threshold(0.999)
    assert g == pytest.approx(chi2.ppf(0.999, 1))
    _, _, inn = kalman.update(x, P, z, H, 0.25, gate=g)
    assert inn.rejected[1] and not inn.used[1]
    assert inn.used.sum() == (nis[np.arange(6) != 1] <= g).sum()


def test_predict_is_phi_p_phi_t_plus_q():
    rng = np.random.default_rng(3)
    x, P, _, _ = _problem(seed=3)
    Phi = rng.normal(size=(9, 9))
    Q = np.diag(rng.uniform(0.1, 1, 9))
    xp, Pp = kalman.predict(x, P, Phi, Q)
    np.testing.assert_allclose(xp, Phi @ x)
    np.testing.assert_allclose(Pp, Phi @ P @ Phi.T + Q, rtol=1e-12)
    # a covariance of the leading 5 states: the mean is propagated whole, the covariance by its block
    xp, Pp = kalman.predict(x, P[:5, :5], Phi, Q)
    np.testing.assert_allclose(xp, Phi @ x)
    np.testing.assert_allclose(Pp, Phi[:5, :5] @ P[:5, :5] @ Phi[:5, :5].T + Q[:5, :5], rtol=1e-12)


def test_no_measurement_changes_nothing():
    x, P, H, z = _problem()
    x1, P1, inn = kalman.update(x, P, z, H, 0.25, offered=np.zeros(6, bool))
    assert x1 is x and P1 is P and inn.log_likelihood == 0.0 and inn.y.size == 0
