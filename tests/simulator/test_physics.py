"""The simulator's finite-element solver against the closed-form Bessel series."""

import numpy as np
from scipy.special import j0, j1, jn_zeros

from simulator import disk_fem_mesh
from simulator.physics import MembraneFem

MU, D, RHO, A = 950.0, 0.1, 0.08, 60.0
OMEGA, P = 2 * np.pi * 0.653, 5.0


def bessel_series(r, t, n_terms=300):
    """Steady state of a uniformly loaded membrane under p(t) = P cos(w t), closed form."""
    c = jn_zeros(0, n_terms)
    k = c / A
    b = 2.0 / (c * j1(c))  # projection of 1 onto J0(k r) over the disk
    H = b / (MU * k**2 - RHO * OMEGA**2 + 1j * D * OMEGA)
    return np.real(P * np.exp(1j * OMEGA * t) * (j0(np.outer(r, k)) @ H))


def _fem_error(h, seconds=1.0):
    mesh = disk_fem_mesh(A, h)
    fem = MembraneFem(mesh, mu=MU, d=D, rho=RHO, shape=np.ones(len(mesh.nodes)), dt=1 / 288)
    fem.start_periodic(0.0, OMEGA, np.array([0.0, P]))
    r = np.array([0.0, 12.0, 27.0, 41.0, 54.0])
    I = mesh.interpolation(np.column_stack([r * np.cos(0.4), r * np.sin(0.4)]))
    e0 = np.abs(I @ fem.field() - bessel_series(r, 0.0)).max()
    for i in range(int(seconds * 288)):
        fem.step(P * np.cos(OMEGA * (i + 1) / 288))
    e1 = np.abs(I @ fem.field() - bessel_series(r, fem.t)).max()
    return e0, e1


def test_fem_converges_to_the_bessel_series():
    e6, _ = _fem_error(6.0, 0.0)
    e3, e3_late = _fem_error(3.0, 1.5)
    assert e6 / e3 > 3.5          # second order: halving h divides the error by ~4
    assert e3 < 0.06              # mm, on a deflection of ~6.5 mm
    assert e3_late < 1.2 * e3 + 0.01  # Newmark stepping stays on the periodic solution
