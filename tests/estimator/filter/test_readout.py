"""Read-out of the state (estimator/readout.py): deflections against the Bessel modes evaluated by
scipy, the rim, and the standard deviation against the covariance."""

import numpy as np
import pytest

from estimator import MembraneEstimator

from .test_estimator import _paper


def test_rim_deflection_is_zero_with_zero_std():
    est = MembraneEstimator(_paper())
    est.update(np.ones(30), None, 0.0)
    mean, std = est.deflection([60.0, 60.0], [0.3, 2.0])
    np.testing.assert_allclose(mean, 0.0, atol=1e-12)
    np.testing.assert_allclose(std, 0.0, atol=1e-12)
    xy, faces, m, s = est.mesh(5, 12, t=0.1)
    assert xy.shape == (61, 2) and faces.shape == (12 * 9, 3) and m.shape == s.shape == (61,)


def test_deflection_and_std_are_the_bessel_modes_and_the_covariance():
    """With the modal amplitudes and their covariance set, the deflection anywhere is
    sum_i alpha_i cos/sin(n_i phi) J_n_i(j_n_i,m_i r / a) (Eq. (7), the zeros and J from scipy) and
    its variance psi^T P_alpha psi."""
    from scipy.special import jn_zeros, jv

    est = MembraneEstimator(_paper())
    b, n_ef, a = est.basis, est.n_ef, est.config.radius_mm
    rng = np.random.default_rng(4)
    est.x[:n_ef] = rng.normal(0, 1, n_ef)
    L = rng.normal(0, 0.1, (n_ef, n_ef))
    est.P[:n_ef, :n_ef] = L @ L.T + 0.01 * np.eye(n_ef)
    r, phi = rng.uniform(0, a, 50), rng.uniform(-np.pi, np.pi, 50)
    psi = np.column_stack([(np.sin if s else np.cos)(n * phi) * jv(n, jn_zeros(n, m)[-1] / a * r)
                           for n, m, s in zip(b.n, b.m, b.is_sin)])
    mean, std = est.deflection(r, phi)
    np.testing.assert_allclose(mean, psi @ est.x[:n_ef], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(std, np.sqrt(np.einsum("pi,ij,pj->p", psi, est.P[:n_ef, :n_ef], psi)), rtol=1e-10)
    with pytest.raises(ValueError, match="r must lie in"):
        est.deflection([a + 1.0], [0.0])
