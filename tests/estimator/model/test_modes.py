"""The modal basis and the collocation system against closed forms and finite differences."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import optimize, special

from estimator.model.modes import ModalBasis, bessel_zeros, collocation_system, disk_mesh, excitation_shapes


def test_bessel_zeros_against_root_bracketing():
    # Independent: bracket sign changes of J_n on a fine grid and refine with brentq.
    zeros = bessel_zeros(4, 3)
    grid = np.linspace(0.5, 20, 20000)
    for n in range(5):
        j = special.jv(n, grid)
        idx = np.flatnonzero(np.sign(j[:-1]) != np.sign(j[1:]))[:3]
        ref = [optimize.brentq(lambda x: special.jv(n, x), grid[i], grid[i + 1], xtol=1e-14) for i in idx]
        np.testing.assert_allclose(zeros[n], ref, rtol=1e-12)
    assert zeros[0, 0] == pytest.approx(2.404825557695773, abs=1e-12)


def test_eigenfunction_count_drops_sin0():
    basis = ModalBasis(3, 3, 60.0)
    assert basis.size == 21  # the paper's 21 eigenfunctions, M (2N + 1)
    assert not np.any(basis.is_sin & (basis.n == 0))
    assert np.all(np.diff(basis.k) >= 0)
    assert ModalBasis(2, 0, 1.0).size == 2 and ModalBasis(1, 4, 1.0).size == 9


@settings(max_examples=30, deadline=None)
@given(M=st.integers(1, 4), N=st.integers(0, 4), a=st.floats(1.0, 100.0), phi=st.floats(-10, 10))
def test_rim_values_are_zero(M, N, a, phi):
    basis = ModalBasis(M, N, a)
    np.testing.assert_allclose(basis.values([a], [phi]), 0.0, atol=1e-12)


def _fd_laplacian(basis, x, y, h):
    f = lambda xx, yy: basis.values(np.hypot(xx, yy), np.arctan2(yy, xx))  # noqa: E731
    return (f(x + h, y) + f(x - h, y) + f(x, y + h) + f(x, y - h) - 4 * f(x, y)) / h**2


@pytest.mark.parametrize("xy", [(11.0, 7.0), (-30.0, 22.0), (0.3, -45.0), (0.0, 0.0), (2.0, 1.0)])
def test_laplacian_against_cartesian_finite_differences(xy):
    # The 5-point stencil in x, y knows nothing of the polar form (the paper's Eq. (5) typo).
    basis = ModalBasis(3, 3, 60.0)
    x, y = np.array([xy[0]]), np.array([xy[1]])
    r, phi = np.hypot(x, y), np.arctan2(y, x)
    lap = basis.laplacian(r, phi)
    fd = _fd_laplacian(basis, x, y, 1e-2)
    np.testing.assert_allclose(lap, fd, atol=2e-6)
    # ... and the eigenvalue identity laplacian(psi) = -k^2 psi
    np.testing.assert_allclose(lap, -(basis.k**2) * basis.values(r, phi), atol=1e-10)


def test_paper_laplacian_typo_would_break_the_identity():
    basis = ModalBasis(2, 2, 60.0)
    r, phi = np.array([20.0]), np.array([0.4])
    n, k = basis.n, basis.k
    psi = basis.values(r, phi)
    theta = np.where(basis.is_sin, np.sin(n * phi), np.cos(n * phi))
    d1 = theta * k * special.jvp(n, k * r, 1)
    d2 = theta * k**2 * special.jvp(n, k * r, 2)
    swapped = d2 + d1 / r**2 - n**2 * psi / r  # Eq. (5) as printed
    assert np.max(np.abs(swapped + k**2 * psi)) > 1e-3


def _markers(n, a=60.0, seed=0):
    rng = np.random.default_rng(seed)
    return a * np.sqrt(rng.uniform(0.01, 0.9, n)), rng.uniform(-np.pi, np.pi, n)


@pytest.mark.parametrize("n_cp", [21, 30])
def test_reduced_system_is_the_decoupled_modal_equations(n_cp):
    mu, d, rho = 950.0, 0.1, 0.08
    basis = ModalBasis(3, 3, 60.0)
    r, phi = _markers(n_cp)
    sys = collocation_system(basis, r, phi, mu=mu, d=d, rho=rho, excitation="uniform", n_te=1)
    n = basis.size
    # rho a'' + d a' + mu k^2 a = b (p + w~):  a'' = -(mu/rho) k^2 a - (d/rho) a' + Psi^+ (X p + w) / rho
    A_ref = np.block([[np.zeros((n, n)), np.eye(n)], [-np.diag(mu / rho * basis.k**2), -d / rho * np.eye(n)]])
    Psi_pinv = np.linalg.lstsq(basis.values(r, phi), np.eye(n_cp), rcond=None)[0]
    B_ref = np.vstack([np.zeros((n, n_cp)), Psi_pinv / rho])
    np.testing.assert_allclose(sys.A_r, A_ref, atol=1e-7 * np.abs(A_ref).max())
    np.testing.assert_allclose(sys.B_r, B_ref, atol=1e-9 * np.abs(B_ref).max())
    # and E beta' = A beta + B u holds for the reduced solution when N_CP = N_EF (exactly determined)
    if n_cp == n:
        beta, u = np.random.default_rng(1).normal(size=2 * n), np.random.default_rng(2).normal(size=n_cp)
        np.testing.assert_allclose(sys.E @ (sys.A_r @ beta + sys.B_r @ u), sys.A @ beta + sys.B @ u, atol=1e-9)


def test_too_few_collocation_points_says_how_many():
    basis = ModalBasis(3, 3, 60.0)
    r, phi = _markers(15)
    with pytest.raises(ValueError, match=r"at least 21 collocation points"):
        collocation_system(basis, r, phi, mu=1.0, d=0.0, rho=1.0)
    # 30 points on one circle cannot separate the radial modes
    with pytest.raises(ValueError, match="general position"):
        collocation_system(basis, np.full(30, 20.0), np.linspace(0, 2 * np.pi, 30, endpoint=False), mu=1, d=0, rho=1)


def test_excitation_shapes():
    basis = ModalBasis(2, 1, 10.0)
    r, phi = _markers(7, 10.0)
    X = excitation_shapes("uniform", 3, basis, r, phi)
    np.testing.assert_array_equal(X[:, 0], 1.0)
    np.testing.assert_allclose(X[:, 1:], basis.values(r, phi)[:, :2])
    np.testing.assert_allclose(excitation_shapes("modes", 2, basis, r, phi), basis.values(r, phi)[:, :2])
    with pytest.raises(ValueError, match="n_te=9"):
        excitation_shapes("modes", 9, basis, r, phi)
    with pytest.raises(ValueError, match="excitation must be"):
        excitation_shapes("gaussian", 1, basis, r, phi)


def test_disk_mesh_area_and_orientation():
    xy, faces = disk_mesh(60.0, 10, 36)
    p = xy[faces]
    signed = 0.5 * ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1]))
    assert np.all(signed > 0)
    polygon = 0.5 * 36 * 60.0**2 * np.sin(2 * np.pi / 36)  # inscribed regular 36-gon
    assert signed.sum() == pytest.approx(polygon, rel=1e-12)
    np.testing.assert_allclose(np.hypot(*xy[-36:].T), 60.0)
