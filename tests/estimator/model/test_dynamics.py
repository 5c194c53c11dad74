"""Exact discretisation against scipy's ODE solver and closed forms."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from estimator import MembraneConfig, MembraneDynamics, coefficients_to_state, fourier_design, van_loan
from estimator.model.excitation import oscillator_bank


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


def _block_part(dyn):
    """The generator with the mode blocks' round-off coupling (1e-11 of A_r, from the collocation's
    pseudo-inverse) removed: what the closed form represents exactly."""
    A = dyn.A_c.copy()
    ne = dyn.n_ef
    keep = np.zeros((2 * ne, 2 * ne), bool)
    i = np.arange(ne)
    for r in (0, ne):
        for c in (0, ne):
            keep[i + r, i + c] = True
    A[: 2 * ne, : 2 * ne][~keep] = 0.0
    return A


@pytest.mark.parametrize("kw", [{}, {"n_tr": 2, "omega_resp": 1.6}, {"n_tr": 1, "n_sb": 1, "omega_resp": 1.5},
                                {"n_te": 3, "excitation": "modes"}, {"d": 30.0}, {"mu": 50.0, "d": 0.0}])
def test_closed_form_transition_against_scipys_expm(kw):
    """Phi of the closed form (estimator.model.dynamics.ClosedFormTransition) at the model's and at other
    (tracked) fundamentals, over steps from 0 to 0.5 s: scipy's expm of the generator to 1e-13 of
    Phi's largest entry (the block part), 1e-9 with the round-off coupling left in."""
    from scipy.linalg import expm

    dyn = MembraneDynamics(_config(**kw))
    assert dyn._closed is not None
    G = dyn.G_omega
    for om in (dyn.omegas, (dyn.omegas[0] * 1.13, dyn.omegas[1] * 0.9)):
        d0, d1 = om[0] - dyn.omegas[0], om[1] - dyn.omegas[1]
        for dt in (0.0, 1e-7, 1 / 72, 0.2, 0.5):
            ref = expm((_block_part(dyn) + d0 * G[0] + d1 * G[1]) * dt)
            Phi = dyn._closed(dt, om)
            scale = np.abs(ref).max()
            assert np.abs(Phi - ref).max() <= 1e-13 * scale, (om, dt, np.abs(Phi - ref).max() / scale)
            full = expm(dyn.generator(om) * dt)
            assert np.abs(Phi - full).max() <= 1e-9 * scale
    # the discretisation uses it
    np.testing.assert_array_equal(dyn.discretize(0.05, (dyn.omegas[0] * 1.1, dyn.omegas[1]))[0],
                                  dyn._closed(dyn.key(0.05) * 1e-12, (dyn.omegas[0] * 1.1, dyn.omegas[1])))


def test_closed_form_refuses_coupled_modes_and_critical_damping():
    """Where the form does not hold, no closed form (expm is used): modes coupled by the
    collocation, or a mode damped critically (its eigenvectors coincide)."""
    from estimator.model.dynamics import ClosedFormTransition

    dyn = MembraneDynamics(_config())
    ne, nb = dyn.n_ef, 2 * dyn.n_ef
    Gc, Gr = dyn.G_omega[0, nb:, nb:], dyn.G_omega[1, nb:, nb:]
    coupled = dyn.A_c.copy()
    coupled[ne, 1] = 1e-6 * np.abs(coupled).max()              # alpha'_0 driven by alpha_1
    assert ClosedFormTransition.of(coupled, ne, Gc, Gr) is None
    critical = dyn.A_c.copy()
    w = 4.0
    critical[ne, 0], critical[ne, ne] = -(w ** 2), -2 * w       # alpha'' = -w^2 alpha - 2 w alpha'
    assert ClosedFormTransition.of(critical, ne, Gc, Gr) is None
    assert ClosedFormTransition.of(dyn.A_c, ne, Gc, Gr) is not None


def _lyapunov_q(A_c, Qc, dt):
    """Q of a step by integrating P' = A_c P + P A_c^T + Qc from P(0) = 0 (scipy's DOP853)."""
    n = A_c.shape[0]
    lyap = lambda t, p: (A_c @ p.reshape(n, n) + p.reshape(n, n) @ A_c.T + Qc).ravel()
    return solve_ivp(lyap, (0, dt), np.zeros(n * n), rtol=1e-11, atol=1e-12, method="DOP853").y[:, -1].reshape(n, n)


def test_discretisations_are_shared_across_models_only_where_their_inputs_are_equal():
    from estimator.model import dynamics

    dynamics.clear_shared_cache()
    dt = 0.05
    a = MembraneDynamics(_config())
    Pa, Qa = a.discretize(dt)
    b = MembraneDynamics(_config())                 # the same model built again: found, not computed
    Pb, Qb = b.discretize(dt)
    assert Pb is Pa and Qb is Qa
    # another noise level: the same Phi (it does not depend on the noise), its own Q
    c = MembraneDynamics(_config(sigma_w=5.0))
    Pc, Qc = c.discretize(dt)
    assert Pc is Pa and Qc is not Qa
    Q_ref = _lyapunov_q(c.A_c, c.Qc, dt)
    np.testing.assert_allclose(Qc, Q_ref, rtol=1e-7, atol=1e-9 * np.abs(Q_ref).max())
    # another material: its own Phi, against scipy's ODE solver
    d = MembraneDynamics(_config(mu=1.7 * _config().mu))
    Pd, _ = d.discretize(dt)
    x0 = np.random.default_rng(1).normal(size=d.n)
    sol = solve_ivp(lambda t, x: d.A_c @ x, (0, dt), x0, rtol=1e-12, atol=1e-12, method="DOP853")
    np.testing.assert_allclose(Pd @ x0, sol.y[:, -1], rtol=1e-8, atol=1e-9)
    # at a tracked fundamental, a model built afresh with a cold cache gives the same bits
    om = (a.omegas[0] * 1.013, a.omegas[1])
    warm = MembraneDynamics(_config()).discretize(dt, om)
    dynamics.clear_shared_cache()
    cold = MembraneDynamics(_config()).discretize(dt, om)
    assert all(np.array_equal(w, c_) for w, c_ in zip(warm, cold))


def test_shared_discretisations_stay_within_their_byte_budget(monkeypatch):
    from estimator.model import dynamics

    dynamics.clear_shared_cache()
    dyn = MembraneDynamics(_config())
    budget = 5 * dyn.A_c.nbytes
    monkeypatch.setattr(dynamics, "SHARED_CACHE_BYTES", budget)
    steps = [0.01 * (k + 1) for k in range(8)]
    for dt in steps:
        dyn.discretize(dt)
    shared = dynamics._SHARED
    assert shared._bytes == sum(size for _, size in shared._d.values()) <= budget
    assert len(shared._d) == 5                      # the five latest of sixteen (Phi and Q of each step)
    # the oldest steps were dropped: a new model computes them again, to the same values
    again = MembraneDynamics(_config())
    Phi, _ = again.discretize(steps[0])
    np.testing.assert_array_equal(Phi, dyn.discretize(steps[0])[0])
    dynamics.clear_shared_cache()


def _discretise_in_child(queue):
    queue.put(float(MembraneDynamics(_config()).discretize(0.02)[0][0, 0]))


def test_a_forked_child_is_not_held_up_by_the_parents_lock_on_the_shared_cache():
    """The fit's workers are forked: a lock another thread held at the fork must not stop them."""
    import multiprocessing

    from estimator.model import dynamics

    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    with dynamics._SHARED._lock:                    # held, as by another thread, while forking
        child = ctx.Process(target=_discretise_in_child, args=(queue,))
        child.start()
    try:
        value = queue.get(timeout=60)
        child.join(timeout=60)
    finally:
        if child.is_alive():
            child.kill()
    assert child.exitcode == 0
    assert value == MembraneDynamics(_config()).discretize(0.02)[0][0, 0]
