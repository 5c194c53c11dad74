"""The whole state's transition (estimator/transition.py): the tracked frequency's column is the
derivative of the oscillators' exact transition (central differences of scipy-checked Phi), and
the compiled kernel's blocks and the dense transition are one matrix."""

import numpy as np

from estimator import MembraneConfig, MembraneEstimator


def _estimator(**kw):
    rng = np.random.default_rng(5)
    r, phi = 60 * np.sqrt(rng.uniform(0.02, 0.8, 10)), rng.uniform(-np.pi, np.pi, 10)
    cfg = MembraneConfig(marker_r_mm=r, marker_phi=phi, M=1, N=1, n_tp=3, omega=2 * np.pi * 1.1, frequency="track",
                         **kw)
    est = MembraneEstimator(cfg)
    est.x[:est.n_base] = rng.normal(0, 1, est.n_base)
    return est


def test_the_frequency_column_is_the_derivative_of_the_oscillators_transition():
    est = _estimator()
    dt, nb, nz = 1 / 72, 2 * est.n_ef, est.n_z
    Phi_x, _ = est.transition(dt)
    col = Phi_x[nb:est.n_base, est.n_base]                     # d z+ / d(delta omega), the oscillator rows
    w0, w1 = est.omega_ref
    h = 1e-6 * w0
    plus = est.dynamics.discretize(dt, (w0 + h, w1))[0][nb:, nb:]
    minus = est.dynamics.discretize(dt, (w0 - h, w1))[0][nb:, nb:]
    fd = (plus - minus) / (2 * h) @ est.x[nb:est.n_base]
    np.testing.assert_allclose(col, fd, rtol=1e-6, atol=1e-9 * np.abs(fd).max())
    assert nz == col.size


def test_the_kernel_blocks_and_the_dense_transition_are_one_matrix():
    est = _estimator(rest_offsets=True)
    dt, nb = 2 / 72, 2 * est.n_ef
    Bd, C, D, Q = est.kernel_blocks(dt)
    D = D.copy()
    est.fill_frequency_columns(D, dt, est.x)
    Phi_x, Q_x = est.transition(dt)
    i = np.arange(est.n_ef)
    B = np.zeros((nb, nb))
    B[i, i], B[i, est.n_ef + i], B[est.n_ef + i, i], B[est.n_ef + i, est.n_ef + i] = Bd
    np.testing.assert_allclose(Phi_x[:nb, :nb], B, rtol=0, atol=1e-12)
    np.testing.assert_allclose(Phi_x[:nb, nb:], C, rtol=0, atol=1e-12)
    np.testing.assert_allclose(Phi_x[nb:, nb:], D, rtol=0, atol=1e-12)
    np.testing.assert_allclose(Phi_x[nb:, :nb], 0.0)
    np.testing.assert_allclose(Q_x, Q, rtol=1e-12, atol=1e-15)
