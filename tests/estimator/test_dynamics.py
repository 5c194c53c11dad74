"""Exact discretisation against scipy's ODE solver and closed forms."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from estimator import MembraneConfig, MembraneDynamics, coefficients_to_state, fourier_design, van_loan
from estimator.excitation import oscillator_bank


def _config(**kw):
    rng = np.random.default_rng(3)
    n = 12
    base = dict(marker_r_mm=60 * np.sqrt(rng.uniform(0.02, 0.8, n)), marker_phi=rng.uniform(-3, 3, n),
                M=2, N=1, n_tp=2, sigma_w=3.0, sigma_theta=1.5)
    return MembraneConfig(**{**base, **kw})


@pytest.mark.parametrize("dt", [1 / 72, 0.05, 0.37])
def test_transition_and_process_noise_against_solve_ivp(dt):
    dyn = MembraneDynamics(_config())
    A_c, Qc, n = dyn.A_c, dyn.Qc, dyn.n
    Phi, Q = dyn.discretize(dt)
    x0 = np.random.default_rng(0).normal(size=n)
    sol = solve_ivp(lambda t, x: A_c @ x, (0, dt), x0, rtol=1e-12, atol=1e-12, method="DOP853")
    np.testing.assert_allclose(Phi @ x0, sol.y[:, -1], rtol=1e-8, atol=1e-9)
    # Q solves the Lyapunov ODE P' = A_c P + P A_c^T + Qc, P(0) = 0
    lyap = lambda t, p: (A_c @ p.reshape(n, n) + p.reshape(n, n) @ A_c.T + Qc).ravel()  # noqa: E731
    solq = solve_ivp(lyap, (0, dt), np.zeros(n * n), rtol=1e-11, atol=1e-12, method="DOP853")
    Q_ref = solq.y[:, -1].reshape(n, n)
    np.testing.assert_allclose(Q, Q_ref, rtol=1e-7, atol=1e-9 * np.abs(Q_ref).max())
    np.testing.assert_allclose(dyn.transition(dt), Phi)


def test_single_undamped_mode_is_a_rotation():
    w, dt = 3.7, 0.21
    F = np.array([[0.0, 1.0], [-(w**2), 0.0]])
    Phi, Q = van_loan(F, np.zeros((2, 2)), dt)
    ref = np.array([[np.cos(w * dt), np.sin(w * dt) / w], [-w * np.sin(w * dt), np.cos(w * dt)]])
    np.testing.assert_allclose(Phi, ref, atol=1e-13)
    np.testing.assert_allclose(Q, 0.0, atol=1e-15)
    # white acceleration noise of intensity q on a free mass: Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]
    _, Q = van_loan(np.array([[0.0, 1.0], [0.0, 0.0]]), np.diag([0.0, 2.0]), dt)
    np.testing.assert_allclose(Q, 2.0 * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]), rtol=1e-12)


def test_oscillator_bank_reproduces_the_fourier_series():
    omega, n_tp = 2 * np.pi * 0.9, 3
    Omega, C = oscillator_bank(2, n_tp, omega)
    theta = np.random.default_rng(5).normal(size=(2, 2 * n_tp + 1))
    z0 = coefficients_to_state(theta, 0.3, omega)
    np.testing.assert_allclose(C @ z0, theta @ fourier_design(0.3, n_tp, omega)[0], atol=1e-12)
    sol = solve_ivp(lambda t, z: Omega @ z, (0.3, 1.7), z0, rtol=1e-12, atol=1e-12, method="DOP853")
    np.testing.assert_allclose(sol.y[:, -1], coefficients_to_state(theta, 1.7, omega), atol=1e-9)


def test_exact_response_to_the_fourier_input():
    """A single forced mode: Phi of the joined system gives the closed-form forced response."""
    c = _config(M=1, N=0, n_tp=1, excitation="modes", sigma_w=0.0, sigma_theta=0.0, d=0.3)
    dyn = MembraneDynamics(c)
    k = dyn.basis.k[0]
    # p(t) = a cos(w t): the steady state of rho a'' + d a' + mu k^2 a = p
    a = 2.0
    H = 1.0 / (c.mu * k**2 - c.rho * c.omega**2 + 1j * c.d * c.omega)
    alpha = lambda t: np.real(a * H * np.exp(1j * c.omega * t))  # noqa: E731
    dalpha = lambda t: np.real(1j * c.omega * a * H * np.exp(1j * c.omega * t))  # noqa: E731
    t0, t1 = 0.2, 0.2 + 1.3
    x0 = np.concatenate([[alpha(t0), dalpha(t0)], coefficients_to_state(np.array([[0.0, a, 0.0]]), t0, c.omega)])
    x1 = dyn.transition(t1 - t0) @ x0
    np.testing.assert_allclose(x1[:2], [alpha(t1), dalpha(t1)], rtol=1e-9, atol=1e-12)
    # and the oscillator state has turned by w (t1 - t0): the same series, later
    np.testing.assert_allclose(x1[2:], coefficients_to_state(np.array([[0.0, a, 0.0]]), t1, c.omega), atol=1e-12)


def test_negative_step_is_refused():
    with pytest.raises(ValueError, match="must not go backwards"):
        MembraneDynamics(_config()).discretize(-0.01)
