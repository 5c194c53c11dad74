"""The transition model: Eq. (14) joined with the excitation oscillators, discretised exactly.

State ``x = (alpha, alpha', z)``: ``N_EF`` modal amplitudes (mm), their rates, and the
``N_TE (2 N_TP + 1)`` oscillator states of the time parts ``p_i`` (see
:mod:`estimator.excitation`). In continuous time::

    x' = A_c x + noise,   A_c = [[A_r, B_r X C],      Q_c = [[B_r (sigma_w^2 I) B_r^T, 0],
                                 [0,   Omega]],             [0, sigma_theta^2 I]],

where ``A_r = E^+ A`` and ``B_r = E^+ B`` are the reduced Eq. (14), ``X`` maps the time
parts to forces at the collocation points (Eq. (12)) and ``C`` reads ``p`` from ``z``
(``A_c`` is the continuous generator; filterpy's and Stone Soup's ``F`` is the discrete
``Phi``). The system is linear and time-invariant, so for any step ``dt`` the exact
discrete model is ``Phi = expm(A_c dt)`` and ``Q = int_0^dt expm(A_c s) Q_c expm(A_c s)^T ds``,
the latter by Van Loan's method (C. F. Van Loan, "Computing integrals involving the matrix exponential",
IEEE TAC 23(3), 1978).
"""

from __future__ import annotations

from collections import OrderedDict

import warnings

import numpy as np
from scipy.linalg import expm

from .config import MembraneConfig
from .excitation import frequency_generators, oscillator_bank
from .model import CollocationSystem, ModalBasis, collocation_system

__all__ = ["MembraneDynamics", "van_loan"]


def van_loan(A_c: np.ndarray, Qc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of ``x' = A_c x + w``, ``E[w w^T] = Qc delta``, over ``dt``.

    Returns
    -------
    Phi, Q : ndarray of shape (n, n)
    """
    n = A_c.shape[0]
    C = np.zeros((2 * n, 2 * n))
    # (overflow here is reported by the caller as a ValueError, not as a warning)
    C[:n, :n] = -A_c
    C[:n, n:] = Qc
    C[n:, n:] = A_c.T
    with np.errstate(over="ignore", invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        Ed = expm(C * dt)
    Phi = Ed[n:, n:].T
    Q = Phi @ Ed[:n, n:]
    return Phi, 0.5 * (Q + Q.T)


class MembraneDynamics:
    """Continuous model of a config and its cached exact discretisations.

    Attributes
    ----------
    basis : ModalBasis
    colloc : CollocationSystem
    A_c : ndarray of shape (n, n)
        Continuous generator of ``x = (alpha, alpha', z)``.
    Qc : ndarray of shape (n, n)
        Continuous process-noise intensity.
    readout : ndarray of shape (N_TE, n_z)
        ``C`` of ``p = C z``: the time parts from the oscillator states.
    n_ef, n_z : int
        Sizes of ``alpha`` and ``z``; ``n = 2 n_ef + n_z``.
    """

    def __init__(self, config: MembraneConfig, *, cache_size: int = 256):
        c = config
        self.basis = ModalBasis(c.M, c.N, c.radius_mm)
        r_c, phi_c = c.collocation_points()
        self.colloc: CollocationSystem = collocation_system(
            self.basis, r_c, phi_c, mu=c.mu, d=c.d, rho=c.rho, excitation=c.excitation, n_te=c.n_te
        )
        self.omegas = c.omegas                               # the fundamentals of A_c
        Omega, C = oscillator_bank(c.n_te, c.n_tp, c.omega, n_tr=c.n_tr, n_sb=c.n_sb, omega_resp=self.omegas[1])
        self.n_ef, self.n_z = self.basis.size, Omega.shape[0]
        nb = 2 * self.n_ef
        n = nb + self.n_z
        A_c = np.zeros((n, n))
        A_c[:nb, :nb] = self.colloc.A_r
        A_c[:nb, nb:] = self.colloc.B_r @ self.colloc.X @ C
        A_c[nb:, nb:] = Omega
        Qc = np.zeros((n, n))
        Qc[:nb, :nb] = c.sigma_w**2 * (self.colloc.B_r @ self.colloc.B_r.T)
        Qc[nb:, nb:] = c.sigma_theta**2 * np.eye(self.n_z)
        self.A_c, self.Qc, self.readout = A_c, Qc, C
        Gc, Gr = frequency_generators(c.n_te, c.n_tp, c.n_tr, c.n_sb)
        self.G_omega = np.zeros((2, n, n))          # d A_c / d omega_c, d A_c / d omega_r
        self.G_omega[0, nb:, nb:], self.G_omega[1, nb:, nb:] = Gc, Gr
        self._cache: OrderedDict[tuple, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._phi_cache: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._q_cache: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._cache_size = cache_size

    @property
    def n(self) -> int:
        return self.A_c.shape[0]

    @staticmethod
    def key(dt: float) -> int:
        """The cache key of a step: ``dt`` in whole picoseconds (merges round-off jitter of
        ``t_k+1 - t_k``); a negative or non-finite step is an error."""
        if not np.isfinite(dt) or dt < 0:
            raise ValueError(f"time step dt={dt!r} must be finite and >= 0 (timestamps must not go backwards)")
        return int(round(dt * 1e12))

    def _remember(self, cache: OrderedDict, key: int, value):
        cache[key] = value
        if len(cache) > self._cache_size:
            cache.popitem(last=False)
        return value

    def generator(self, omegas=None) -> np.ndarray:
        """``A_c`` at the fundamentals ``omegas = (omega_c, omega_r)`` (default: the config's)."""
        if omegas is None or tuple(omegas) == self.omegas:
            return self.A_c
        d0, d1 = omegas[0] - self.omegas[0], omegas[1] - self.omegas[1]
        return self.A_c + d0 * self.G_omega[0] + d1 * self.G_omega[1]

    def omega_key(self, omegas) -> tuple[int, int]:
        """The cache key of fundamentals ``omegas`` (None: the config's), to 1e-9 rad/s."""
        om = self.omegas if omegas is None else omegas
        return int(round(om[0] * 1e9)), int(round(om[1] * 1e9))

    #: Relative grid of the fundamentals at which ``Q`` is computed for tracked frequencies.
    Q_GRID = 0.02

    def discretize(self, dt: float, omegas=None) -> tuple[np.ndarray, np.ndarray]:
        """``(Phi, Q)`` for a step ``dt`` >= 0 s (cached at 1 ps resolution) at the fundamentals
        ``omegas`` (default: the config's, exactly). At other fundamentals (tracking) ``Phi`` is
        exact and ``Q`` is that of the nearest point of a 2 % grid of the fundamentals (the
        excitation's noise reaches the modes through the oscillators; it changes little)."""
        key = (self.key(dt), *self.omega_key(omegas))
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        dt = key[0] * 1e-12
        A = self.generator(omegas)
        if omegas is None or tuple(omegas) == self.omegas:
            _, Q = van_loan(A, self.Qc, dt)
        else:
            Q = self._q_near(dt, omegas)
        # Phi from its own expm: inside Van Loan's block matrix a large Qc (sigma_w = 1e9) takes the
        # scaling and squaring with it, and Phi came out with relative errors of 1e-6
        Phi = self._expm(A, dt)
        self._check(Phi, Q, dt)
        return self._remember(self._cache, key, (Phi, Q))

    def _q_near(self, dt: float, omegas) -> np.ndarray:
        g = np.log1p(self.Q_GRID)
        near = tuple(float(np.exp(np.round(np.log(w) / g) * g)) if w > 0 else 0.0 for w in omegas)
        key = (self.key(dt), *self.omega_key(near))
        Q = self._q_cache.get(key)
        if Q is None:
            _, Q = van_loan(self.generator(near), self.Qc, dt)
            Q = self._remember(self._q_cache, key, Q)
        return Q

    def _check(self, Phi, Q, dt) -> None:
        if not (np.all(np.isfinite(Phi)) and (Q is None or np.all(np.isfinite(Q)))):
            raise ValueError(
                f"the model cannot be discretised over dt={dt:.4g} s (non-finite transition): the modes are too "
                f"stiff or too fast for the step (largest |eigenvalue| of A_c x dt = "
                f"{np.abs(np.linalg.eigvals(self.A_c)).max() * dt:.3g}); check mu, rho and d"
            )

    def transition(self, dt: float, omegas=None) -> np.ndarray:
        """``Phi = expm(A_c dt)`` alone, for predicting means (cheaper than :meth:`discretize`).

        A step that is a whole multiple ``k <= 256`` of a step already discretised (at the same
        fundamentals) is ``Phi(dt / k) ** k`` (repeated squaring: the predictions ahead of a
        run at a fixed frame rate cost a few products instead of an ``expm`` each).
        """
        okey = self.omega_key(omegas)
        key = (self.key(dt), *okey)
        hit = self._cache.get(key)
        if hit is not None:
            return hit[0]
        hit = self._phi_cache.get(key)
        if hit is not None:
            return hit
        for (base, *ok), (Phi_b, _) in self._cache.items():
            k = round(key[0] / base) if base > 0 and tuple(ok) == okey else 0
            if 1 < k <= 256 and abs(key[0] - k * base) <= 2:   # a multiple, to 2 ps of round-off
                Phi = np.linalg.matrix_power(Phi_b, k)
                break
        else:
            Phi = self._expm(self.generator(omegas), key[0] * 1e-12)
        self._check(Phi, None, key[0] * 1e-12)
        return self._remember(self._phi_cache, key, Phi)

    def _expm(self, A: np.ndarray, dt: float) -> np.ndarray:
        with np.errstate(over="ignore", invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)   # reported by _check as a ValueError
            return expm(A * dt)
