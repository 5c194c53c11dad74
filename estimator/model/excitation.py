"""The periodic excitation of Eqs. (9), (10) and (13): Fourier series and their reconstruction.

Each time part ``p_i(t) = c_i + sum_j a_ij cos(j w t) + b_ij sin(j w t)`` (Eq. (10)) is
carried as the state of a bank of harmonic oscillators, so that the model stays linear
and time-invariant::

    z_i = (c_i, x_i1, y_i1, ..., x_iJ, y_iJ),   x_ij = a_ij cos(j w t) + b_ij sin(j w t),
                                                y_ij = -a_ij sin(j w t) + b_ij cos(j w t),
    z_i' = Omega z_i with Omega_ij = j w [[0, 1], [-1, 0]],     p_i = c_i + sum_j x_ij.

The coefficient vector ``theta_i = (c_i, a_i1, b_i1, ..., a_iJ, b_iJ)`` and ``z_i(t)`` are
related by a rotation (:func:`coefficients_to_state`).

The paper's reconstruction (end of Section III-A) fits ``theta`` to setpoints ``p^S``
by least squares over past times, Eq. (13): :class:`SlidingFourierFit`.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from scipy.linalg import lapack

from common.units import period_s

__all__ = [
    "oscillator_bank",
    "frequency_generators",
    "fourier_design",
    "coefficients_to_state",
    "state_to_coefficients",
    "SlidingFourierFit",
]


def oscillator_bank(n_te: int, n_tp: int, omega: float, *, n_tr: int = 0, n_sb: int = 0,
                    omega_resp: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Generator and read-out of the oscillator bank.

    Each of the ``n_te`` time parts carries a constant, ``n_tp`` harmonics of the cardiac
    fundamental ``omega``, ``n_tr`` harmonics of the respiratory fundamental ``omega_resp``
    (the dual Fourier series of Richa et al., ICRA 2010), and for each cardiac harmonic j the
    sidebands ``j omega + l omega_resp`` and ``j omega - l omega_resp``, l = 1..n_sb (the
    heartbeat's modulation by breathing):
    ``z_i = (c_i, x_i1, y_i1, ..., x_iJ, y_iJ, x'_i1, y'_i1, ..., x'_iL, y'_iL, sidebands)``.

    Returns
    -------
    Omega : ndarray of shape (n_z, n_z), ``n_z = n_te (1 + 2 n_tp + 2 n_tr + 4 n_tp n_sb)``
        ``z' = Omega z``, ``Omega = omega G_c + omega_resp G_r`` (:func:`frequency_generators`).
    C : ndarray of shape (n_te, n_z)
        The read-out ``p = C z`` (the constant and the first state of every pair).
    """
    Gc, Gr = frequency_generators(n_te, n_tp, n_tr, n_sb)
    per = 1 + 2 * n_tp + 2 * n_tr + 4 * n_tp * n_sb
    C = np.zeros((n_te, n_te * per))
    for i in range(n_te):
        o = i * per
        C[i, o] = 1.0
        C[i, o + 1 : o + per : 2] = 1.0
    return omega * Gc + omega_resp * Gr, C


def frequency_generators(n_te: int, n_tp: int, n_tr: int = 0, n_sb: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(G_c, G_r)`` of shape (n_z, n_z): the oscillator generator per unit cardiac and
    respiratory fundamental. The pair turning at ``j omega_c + l omega_r`` has ``j`` and
    ``l`` times ``[[0, 1], [-1, 0]]`` on it (the derivatives of ``Omega`` with respect to each
    fundamental)."""
    pairs = [(j, 0) for j in range(1, n_tp + 1)] + [(0, j) for j in range(1, n_tr + 1)]
    pairs += [(j, s * l) for j in range(1, n_tp + 1) for l in range(1, n_sb + 1) for s in (1, -1)]
    per = 1 + 2 * len(pairs)
    Gc = np.zeros((n_te * per, n_te * per))
    Gr = np.zeros_like(Gc)
    for i in range(n_te):
        o = i * per
        for q, (jc, jr) in enumerate(pairs):
            a, b = o + 2 * q + 1, o + 2 * q + 2
            Gc[a, b], Gc[b, a] = jc, -jc
            Gr[a, b], Gr[b, a] = jr, -jr
    return Gc, Gr


def fourier_design(t, n_tp: int, omega: float) -> np.ndarray:
    """Rows ``(1, cos(w t), sin(w t), ..., cos(J w t), sin(J w t))`` of Eq. (13).

    Returns
    -------
    ndarray of shape (T, 2 n_tp + 1)
    """
    t = np.atleast_1d(np.asarray(t, dtype=np.float64))
    jwt = np.outer(t, omega * np.arange(1, n_tp + 1))
    out = np.empty((t.size, 2 * n_tp + 1))
    out[:, 0] = 1.0
    out[:, 1::2] = np.cos(jwt)
    out[:, 2::2] = np.sin(jwt)
    return out


def _rotations(t: float, n_tp: int, omega: float) -> tuple[np.ndarray, np.ndarray]:
    jwt = omega * np.arange(1, n_tp + 1) * t
    return np.cos(jwt), np.sin(jwt)


def coefficients_to_state(theta: np.ndarray, t: float, omega: float) -> np.ndarray:
    """Oscillator state ``z(t)`` of Fourier coefficients ``theta`` of shape (n_te, 2 n_tp + 1)."""
    theta = np.asarray(theta, dtype=np.float64)
    n_tp = (theta.shape[1] - 1) // 2
    cos, sin = _rotations(t, n_tp, omega)
    a, b = theta[:, 1::2], theta[:, 2::2]
    z = np.empty_like(theta)
    z[:, 0] = theta[:, 0]
    z[:, 1::2] = a * cos + b * sin
    z[:, 2::2] = -a * sin + b * cos
    return z.ravel()


def state_to_coefficients(z: np.ndarray, t: float, omega: float, n_te: int) -> np.ndarray:
    """Inverse of :func:`coefficients_to_state`: ``theta`` of shape (n_te, 2 n_tp + 1)."""
    z = np.asarray(z, dtype=np.float64).reshape(n_te, -1)
    n_tp = (z.shape[1] - 1) // 2
    cos, sin = _rotations(t, n_tp, omega)
    x, y = z[:, 1::2], z[:, 2::2]
    theta = np.empty_like(z)
    theta[:, 0] = z[:, 0]
    theta[:, 1::2] = x * cos - y * sin
    theta[:, 2::2] = x * sin + y * cos
    return theta


class SlidingFourierFit:
    """Least-squares fit of Eq. (13) over a sliding window of past setpoints.

    Keeps the normal equations ``sum phi phi^T`` and ``sum phi p^T`` of the setpoints
    inside ``[t_last - window_s, t_last]``, adding and removing rows as the window
    slides, and recomputes them from the stored rows whenever as many rows have passed as
    the window holds (so round-off of the running sums cannot accumulate).

    While the setpoints span less than one period, harmonics are not resolved and only the
    constant ``c`` (their mean) is fitted. A small ridge term ``ridge * (number of rows)``
    on the harmonic coefficients (not on the constant) keeps the solve well defined for
    irregular time stamps.

    Parameters
    ----------
    n_te, n_tp : int
        Number of time parts and of harmonics.
    omega : float
        Fundamental angular frequency, rad/s.
    window_s : float
        Window length, s (at least one period ``2 pi / omega``).
    ridge : float
        Relative ridge weight, dimensionless.
    """

    def __init__(self, n_te: int, n_tp: int, omega: float, window_s: float, *, ridge: float = 1e-6):
        period = period_s(omega)
        if not window_s >= period * (1 - 1e-9):
            raise ValueError(
                f"setpoint window_s={window_s!r} must cover at least one period 2 pi / omega = {period:.4g} s"
            )
        self.n_te, self.n_tp, self.omega, self.window_s = n_te, n_tp, omega, window_s
        self.period = period
        self._jw = omega * np.arange(1, n_tp + 1)
        self.ridge = ridge
        p = 2 * n_tp + 1
        self._rows: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        self._AtA = np.zeros((p, p))
        self._Atb = np.zeros((p, n_te))
        self._since_refresh = 0
        self._penalty = np.ones(p)
        self._penalty[0] = 0.0

    def __len__(self) -> int:
        return len(self._rows)

    def add(self, t: float, setpoint: np.ndarray) -> None:
        """Add the setpoints ``p^S(t)`` of shape (n_te,) and drop rows older than the window."""
        jwt = self._jw * t
        phi = np.empty(self._AtA.shape[0])
        phi[0] = 1.0
        phi[1::2] = np.cos(jwt)
        phi[2::2] = np.sin(jwt)
        setpoint = np.asarray(setpoint, dtype=np.float64)
        self._rows.append((t, phi, setpoint))
        self._AtA += phi[:, None] * phi
        self._Atb += phi[:, None] * setpoint
        while self._rows[0][0] < t - self.window_s:
            _, old_phi, old_p = self._rows.popleft()
            self._AtA -= old_phi[:, None] * old_phi
            self._Atb -= old_phi[:, None] * old_p
        self._since_refresh += 1
        if self._since_refresh >= len(self._rows):
            Phi = np.array([r[1] for r in self._rows])
            P = np.array([r[2] for r in self._rows])
            self._AtA, self._Atb = Phi.T @ Phi, Phi.T @ P
            self._since_refresh = 0

    def coefficients(self) -> np.ndarray:
        """Fitted ``theta`` of shape (n_te, 2 n_tp + 1): ``(c, a_1, b_1, ..., a_J, b_J)``."""
        theta = np.zeros((self.n_te, 2 * self.n_tp + 1))
        if not self._rows:
            return theta
        if self._rows[-1][0] - self._rows[0][0] < self.period:
            # Harmonics are not resolved by less than a period of setpoints: the mean only.
            theta[:, 0] = self._Atb[0] / len(self._rows)
            return theta
        M = self._AtA.copy()
        M.ravel()[:: M.shape[0] + 1] += self.ridge * len(self._rows) * self._penalty
        c, info = lapack.dpotrf(M, lower=1)
        if info == 0:
            sol, info = lapack.dpotrs(c, self._Atb, lower=1)
        if info != 0:
            sol = np.linalg.lstsq(M, self._Atb, rcond=None)[0]
        return sol.T.copy()
