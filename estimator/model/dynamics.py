"""The transition model: Eq. (14) joined with the excitation oscillators, discretised exactly.

State ``x = (alpha, alpha', z)``: ``N_EF`` modal amplitudes (mm), their rates, and the
``N_TE (2 N_TP + 1)`` oscillator states of the time parts ``p_i`` (see
:mod:`estimator.model.excitation`). In continuous time::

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

import hashlib
import os
import threading
import warnings
from collections import OrderedDict

import numpy as np
from scipy.linalg import expm

from estimator.model.config import MembraneConfig
from estimator.model.excitation import frequency_generators, oscillator_bank
from estimator.model.modes import CollocationSystem, ModalBasis, collocation_system

__all__ = ["MembraneDynamics", "SHARED_CACHE_BYTES", "clear_shared_cache", "shared_entry", "van_loan"]

#: The bytes of discretisations kept across :class:`MembraneDynamics` objects (see
#: :class:`_SharedCache`): about 700 of the paper model's ``(Phi, Q)`` pairs.
SHARED_CACHE_BYTES = 64 * 2**20


class _SharedCache:
    """Discretisations shared by every :class:`MembraneDynamics` of the process, keyed by a digest
    of everything they are computed from (the generator, the oscillators' generators, the
    config's fundamentals, the noise intensity) and the exact step and fundamentals: a model
    built again with the same parameters (a fit's evaluations that change only a noise level, a
    sweep's runs, the held-out folds' repeats) finds its transitions computed, equal to the bit.
    Least recently used entries go first beyond :data:`SHARED_CACHE_BYTES`; thread-safe."""

    def __init__(self):
        self._d: OrderedDict = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def get(self, key):
        with self._lock:
            hit = self._d.get(key)
            if hit is not None:
                self._d.move_to_end(key)
            return hit

    def put(self, key, value):
        size = sum(a.nbytes for a in value) if isinstance(value, tuple) else value.nbytes
        with self._lock:
            if key in self._d or size > SHARED_CACHE_BYTES:
                return value
            self._d[key] = (value, size)
            self._bytes += size
            while self._bytes > SHARED_CACHE_BYTES:
                _, (_, old) = self._d.popitem(last=False)
                self._bytes -= old
        return value

    def clear(self):
        with self._lock:
            self._d.clear()
            self._bytes = 0

    def after_fork(self):
        """In a forked child (the fit's workers): a fresh lock, in case another thread of the
        parent held this one at the fork."""
        self._lock = threading.Lock()


_SHARED = _SharedCache()
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_SHARED.after_fork)


def clear_shared_cache() -> None:
    """Forget every discretisation shared across :class:`MembraneDynamics` objects."""
    _SHARED.clear()


def shared_entry(key, compute):
    """The process-wide cache's entry ``key`` (:class:`_SharedCache`), ``compute()`` on a miss: a
    key must hold everything the value is computed from."""
    hit = _SHARED.get(key)
    return hit[0] if hit is not None else _SHARED.put(key, compute())


def _digest(*arrays) -> bytes:
    h = hashlib.blake2b(digest_size=20)
    for a in arrays:
        a = np.ascontiguousarray(a, dtype=np.float64)
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    return h.digest()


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


class ClosedFormTransition:
    """``Phi = expm(A_c dt)`` in closed form, for a generator of this model's structure.

    ``A_c = [[A_r, K], [0, Omega]]``: ``A_r`` has one 2 x 2 block per mode on ``(alpha_i,
    alpha'_i)`` (the modes are decoupled), ``Omega = omega_c G_c + omega_r G_r`` turns each
    oscillator pair at ``s = j omega_c + l omega_r`` and leaves the constants. With
    ``A_r = V Lambda V^-1`` (per mode) and ``Omega = W M W^-1`` (``W`` the same for every
    frequency: ``(1, +-i) / sqrt 2`` on each pair, eigenvalues ``+-i s``),

        Phi_11 = V e^(Lambda dt) V^-1,   Phi_22 = the pairs' rotations by s dt,
        Phi_12 = int_0^dt e^(A_r (dt - u)) K e^(Omega u) du = V (K~ o Psi) W^-1,

    ``K~ = V^-1 K W`` and ``Psi_ab = (e^(mu_b dt) - e^(lambda_a dt)) / (mu_b - lambda_a)``
    (its series ``e^(lambda_a dt) dt (1 + x/2 + x^2/6 + x^3/24)``, ``x = (mu_b - lambda_a) dt``,
    where ``|x| < 1e-3``). Only ``Psi`` and the rotations depend on the frequencies, so a tracked
    frequency costs a few element-wise products instead of an ``expm`` of the whole generator. :meth:`of` returns None where ``A_r`` lacks the block form or a mode's
    eigenvectors are ill-conditioned (near critical damping): then ``expm`` it is.
    """

    #: A mode block whose eigenvector matrix is worse conditioned than this is left to expm.
    MAX_CONDITION = 1e6
    #: Entries of ``A_r`` outside the mode blocks up to this fraction of its largest are round-off
    #: (the collocation's pseudo-inverse leaves ~1e-11; ill-placed points that couple the modes
    #: leave 1e-7 and more) and are taken as zero.
    TOL = 1e-10

    def __init__(self, lam, V, Vinv, Winv, Kt, rates, pairs, n_ef: int, n_z: int):
        self.lam, self.V, self.Vinv, self.Winv, self.Kt = lam, V, Vinv, Winv, Kt
        self.rate_c, self.rate_r = rates          # each pair's turning rate per unit cardiac / respiratory omega
        self.pa, self.pb = pairs                  # the pairs' two states
        self.n_ef, self.n_z = n_ef, n_z
        self._p11: dict[float, np.ndarray] = {}

    @classmethod
    def of(cls, A_c: np.ndarray, n_ef: int, Gc: np.ndarray, Gr: np.ndarray) -> ClosedFormTransition | None:
        """The closed form of the generator ``A_c`` (``n_ef`` modes; ``Gc``, ``Gr`` the oscillators'
        generators per unit fundamental), or None where it lacks the structure."""
        ne, nb = n_ef, 2 * n_ef
        n = A_c.shape[0]
        nz = n - nb
        idx = np.arange(ne)
        Ar = A_c[:nb, :nb]
        blocks = np.empty((ne, 2, 2))
        blocks[:, 0, 0], blocks[:, 0, 1] = Ar[idx, idx], Ar[idx, idx + ne]
        blocks[:, 1, 0], blocks[:, 1, 1] = Ar[idx + ne, idx], Ar[idx + ne, idx + ne]
        rest = Ar.copy()
        rest[idx, idx] = rest[idx, idx + ne] = rest[idx + ne, idx] = rest[idx + ne, idx + ne] = 0.0
        scale = max(float(np.abs(Ar).max(initial=0.0)), 1e-300)
        if np.abs(rest).max(initial=0.0) > cls.TOL * scale or (nz and np.abs(A_c[nb:, :nb]).max() > 0):
            return None                                      # coupled modes (the collocation's round-off aside)
        lam, vec = np.linalg.eig(blocks)                     # (ne, 2), (ne, 2, 2)
        if not np.all(np.isfinite(lam)) or np.linalg.cond(vec).max() > cls.MAX_CONDITION:
            return None
        inv = np.linalg.inv(vec)
        # the state's order (alpha_0..alpha_ne-1, alpha'_0..): eigenvector a = (mode i, branch q) at 2 i + q
        V = np.zeros((nb, nb), complex)
        Vinv = np.zeros((nb, nb), complex)
        for q in range(2):
            for r in range(2):
                V[idx + r * ne, 2 * idx + q] = vec[:, r, q]
                Vinv[2 * idx + q, idx + r * ne] = inv[:, q, r]
        # the oscillators: pairs (a, b) with Omega[a, b] = s, Omega[b, a] = -s; the constants alone
        pa, pb = np.nonzero(np.triu(np.abs(Gc) + np.abs(Gr)))
        W = np.zeros((nz, nz), complex)
        free = np.ones(nz, bool)
        free[pa] = free[pb] = False
        W[free, free] = 1.0
        h = 1 / np.sqrt(2)
        W[pa, pa], W[pb, pa] = h, 1j * h                       # eigenvalue +i s in column pa
        W[pa, pb], W[pb, pb] = h, -1j * h                      # -i s in column pb
        Winv = W.conj().T
        if np.abs(W @ Winv - np.eye(nz)).max() > 1e-12:      # pairs overlap: not this structure
            return None
        Kt = Vinv @ A_c[:nb, nb:] @ W
        return cls(lam.reshape(-1), V, Vinv, Winv, Kt, (Gc[pa, pb], Gr[pa, pb]), (pa, pb), ne, nz)

    def __call__(self, dt: float, omegas) -> np.ndarray:
        """``Phi`` over a step ``dt`` at the fundamentals ``omegas = (omega_c, omega_r)``, rad/s."""
        ne, nz = self.n_ef, self.n_z
        nb = 2 * ne
        V, Winv = self.V, self.Winv
        s = self.rate_c * omegas[0] + self.rate_r * omegas[1]
        mu = np.zeros(nz, complex)
        mu[self.pa], mu[self.pb] = 1j * s, -1j * s
        el = np.exp(self.lam * dt)
        gap = mu[None, :] - self.lam[:, None]
        x = gap * dt
        with np.errstate(invalid="ignore", divide="ignore"):    # the divided difference, or its series near 0
            Psi = (np.exp(mu * dt)[None, :] - el[:, None]) / gap
        near = np.abs(x) < 1e-3
        if near.any():
            xn = x[near]
            Psi[near] = np.broadcast_to(el[:, None], x.shape)[near] * dt * (1 + xn / 2 + xn * xn / 6 + xn ** 3 / 24)
        Phi = np.zeros((nb + nz, nb + nz))
        p11 = self._p11.get(dt)                          # the modes' own part: the same at every frequency
        if p11 is None:
            if len(self._p11) >= 64:
                self._p11.pop(next(iter(self._p11)))
            p11 = self._p11[dt] = ((V * el[None, :]) @ self.Vinv).real
        Phi[:nb, :nb] = p11
        Phi[:nb, nb:] = (V @ (self.Kt * Psi) @ Winv).real
        c, sn = np.cos(s * dt), np.sin(s * dt)
        D = Phi[nb:, nb:]
        D[np.arange(nz), np.arange(nz)] = 1.0
        a, b = self.pa, self.pb
        D[a, a], D[b, b], D[a, b], D[b, a] = c, c, sn, -sn
        return Phi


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
        self._closed = ClosedFormTransition.of(A_c, self.n_ef, Gc, Gr)     # None: expm for every Phi
        self._cache: OrderedDict[tuple, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._phi_cache: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._q_cache: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._cache_size = cache_size
        # what every discretisation is computed from, for the process-wide cache (_SharedCache)
        # (Phi: the generator, the oscillators' generators and the fundamentals; Q: the generator and Qc)
        self._digest_phi = _digest(A_c, self.G_omega, np.asarray(self.omegas, float))
        self._digest_noise = _digest(Qc)

    @property
    def digest(self) -> tuple[bytes, bytes]:
        """What this model's discretisations are computed from: digests of the generator, the
        oscillators' generators and the fundamentals (``Phi``), and of the noise intensity."""
        return self._digest_phi, self._digest_noise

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
        if omegas is None or tuple(omegas) == self.omegas:
            Q = shared_entry(("q", *self.digest, key[0]), lambda: van_loan(self.A_c, self.Qc, dt)[1])
        else:
            Q = self._q_near(dt, omegas)
        # Phi on its own: inside Van Loan's block matrix a large Qc (sigma_w = 1e9) takes the
        # scaling and squaring with it, and Phi came out with relative errors of 1e-6
        exact = None if omegas is None else tuple(float(w) for w in omegas)
        Phi = shared_entry(("phi", self._digest_phi, key[0], exact), lambda: self._phi(dt, omegas))
        self._check(Phi, Q, dt)
        return self._remember(self._cache, key, (Phi, Q))

    def _q_near(self, dt: float, omegas) -> np.ndarray:
        g = np.log1p(self.Q_GRID)
        near = tuple(float(np.exp(np.round(np.log(w) / g) * g)) if w > 0 else 0.0 for w in omegas)
        key = (self.key(dt), *self.omega_key(near))
        Q = self._q_cache.get(key)
        if Q is None:
            A = self.generator(near)
            Q = shared_entry(("q", _digest(A) + self._digest_noise, key[0]), lambda: van_loan(A, self.Qc, dt)[1])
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
            Phi = self._phi(key[0] * 1e-12, omegas)
        self._check(Phi, None, key[0] * 1e-12)
        return self._remember(self._phi_cache, key, Phi)

    @property
    def closed_form(self) -> ClosedFormTransition | None:
        """The closed form of ``Phi`` (None where the model lacks its structure: expm)."""
        return self._closed

    def _phi(self, dt: float, omegas) -> np.ndarray:
        """``expm(A_c dt)`` of the generator at ``omegas`` (None: the config's): in closed form where
        the model has its structure (:class:`ClosedFormTransition`), else by scipy's expm."""
        if self._closed is not None:
            with np.errstate(over="ignore", invalid="ignore"):
                return self._closed(dt, self.omegas if omegas is None else omegas)
        return self._expm(self.generator(omegas), dt)

    def _expm(self, A: np.ndarray, dt: float) -> np.ndarray:
        with np.errstate(over="ignore", invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)   # reported by _check as a ValueError
            return expm(A * dt)
