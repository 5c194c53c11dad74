"""The model-based motion estimator: the paper's ``update`` / ``estimate`` interface (IV-C).

:class:`MembraneEstimator` holds the filter state of one membrane. Each frame::

    prior = est.estimate(t_k)                  # prediction step: deflections at all markers
    report = est.update(u_k, mask_k, t_k)      # filter step with the available measurements

``estimate`` does not change the filter; it caches the prediction it made so that an
``update`` at the same time reuses it. Deflection mean and standard deviation at any
point ``(r, phi)`` and on a mesh of the disk are available at any time >= the last update.

Excitation reconstruction (``config.method``):

``'augmented'``
    The oscillator states ``z`` of the Fourier series are part of the Kalman state and
    estimated jointly with ``alpha, alpha'`` (linear, so the filter stays optimal for the
    model); ``sigma_theta`` is their random-walk drift.
``'setpoint'``
    The paper's method. The filter state is ``beta = (alpha, alpha')``; ``z`` is a known
    input computed from Fourier coefficients fitted to setpoints. After each filter step
    ``alpha''`` is taken as the backward difference of the posterior ``alpha'``,
    ``(alpha'_k - alpha'_k-1) / dt``; this is a central difference at the midpoint of the
    step, so the setpoint ``p^S = X^+ (rho Psi alpha'' + d Psi alpha' - mu Psi_mu alpha)``
    (Eq. (12) solved for ``p``) is formed there, with ``alpha``, ``alpha'`` averaged over
    the step, and assigned the midpoint time. ``theta`` is fitted over a sliding window
    (Eq. (13), :class:`~estimator.excitation.SlidingFourierFit`) and the fitted series
    drives the next prediction (exactly, through the oscillator states). Steps longer than
    a tenth of a period give no setpoint (the difference would not resolve the excitation).
    No setpoints are taken during the first ``setpoint_warmup_periods`` periods: the filter's
    start-up transient (from the prior) makes huge accelerations, and fed back as the input
    they could drive the fit away (seen on simulated recordings).
    The discrete process noise of ``beta`` includes the effect of the input's drift
    ``sigma_theta`` within a step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kalman, kernel
from .config import MembraneConfig
from .dynamics import MembraneDynamics
from .excitation import SlidingFourierFit, coefficients_to_state, state_to_coefficients
from .frequency import CARDIAC_BAND_HZ, RESPIRATORY_BAND_HZ, find_fundamentals
from .model import disk_mesh, eigenfunctions_at

__all__ = ["MembraneEstimator", "StepReport", "modal_std"]


def readout_index(config, n_state: int) -> np.ndarray:
    """The state indices that :func:`estimator.run.point_rows` reads: the modal amplitudes, then the frame
    states (the last three of the state, :meth:`MembraneEstimator._static_rows`) when the
    model has them."""
    n_ef = config.n_ef
    if not config.frame_states:
        return np.arange(n_ef)
    return np.concatenate([np.arange(n_ef), np.arange(n_state - 3, n_state)])


def modal_std(psi: np.ndarray, P_alpha: np.ndarray) -> np.ndarray:
    """Standard deviation of the deflection ``psi^T alpha`` (Eq. (7)) under ``cov(alpha) = P_alpha``.

    Parameters
    ----------
    psi : ndarray of shape (P, N_EF) or (N_EF,)
        Eigenfunction rows of the points (``basis.values``).
    P_alpha : ndarray of shape (N_EF, N_EF), or (F, N_EF, N_EF) for a series of frames

    Returns
    -------
    ndarray of shape (P,), (F, P), (F,) or ()
    """
    psi = np.asarray(psi, dtype=np.float64)
    if P_alpha.ndim == 2:
        var = ((psi @ P_alpha) * psi).sum(axis=-1)   # a BLAS product: several times faster than einsum here
    else:
        var = np.einsum("...i,kij,...j->k...", psi, P_alpha, psi)
    return np.sqrt(np.maximum(var, 0.0))


@dataclass(frozen=True, eq=False)
class StepReport:
    """What one ``update`` did.

    Attributes
    ----------
    t : float
        Time of the update, s.
    used : ndarray of bool, shape (n_measurement,)
        Measurements that entered the filter.
    rejected : ndarray of bool, shape (n_measurement,)
        Measurements rejected by the chi-square gate.
    n_nan : int
        Measurements marked available but NaN (counted as missing).
    log_likelihood : float
        ``log N(y; 0, S)`` of the innovation of the used measurements (0 when none).
    nis : float
        Normalised innovation squared ``y^T S^-1 y`` (NaN when nothing was used).
    """

    t: float
    used: np.ndarray
    rejected: np.ndarray
    n_nan: int
    log_likelihood: float
    nis: float

    @property
    def n_used(self) -> int:
        return int(self.used.sum())


def choose_backend(backend: str | None) -> str:
    """``'numba'`` (the compiled kernel of :mod:`estimator.kernel`) when available, else ``'numpy'``."""
    if backend is None:
        return "numba" if kernel.HAVE_NUMBA else "numpy"
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "numba" and not kernel.HAVE_NUMBA:
        raise ValueError("backend 'numba' asked for, but numba is not installed (pip install numba)")
    return backend


BACKENDS = ("numba", "numpy")
#: Breathing needs more periods than a heartbeat to be found, s.
RESPIRATION_ACQUIRE_S = 15.0


class MembraneEstimator:
    """Kalman filter of the collocation membrane model with excitation reconstruction.

    Parameters
    ----------
    config : MembraneConfig
    backend : {'numba', 'numpy'}, optional
        The compiled structured kernel (:mod:`estimator.kernel`, default when numba is
        installed) or the numpy steps of :mod:`estimator.kalman`; the two agree to round-off.

    Attributes
    ----------
    x : ndarray of shape (2 N_EF + n_z,)
        Posterior mean of ``(alpha, alpha', z)`` after the last update.
    P : ndarray of shape (n_f, n_f)
        Its covariance, of all states (``augmented``) or of ``beta`` (``setpoint``).
    t : float or None
        Time of the last update.
    log_likelihood : float
        Sum of the per-step log-likelihoods.
    n_nan : int
        NaN measurements seen so far.
    H : ndarray of shape (n_measurement, N_EF)
        The measurement matrix on ``alpha``, Eq. (7) at the measurement points.
    H_markers : ndarray of shape (n_markers, N_EF)
        The same at every marker (the read-out of ``estimate``).
    measurement_variance : float
        ``sigma_v_mm ** 2``.
    gate_threshold : float or None
        The chi-square gate on the normalised innovation squared (None: no gate).
    """

    def __init__(self, config: MembraneConfig, *, backend: str | None = None):
        self.config = c = config
        self.backend = choose_backend(backend)
        self.dynamics = dyn = MembraneDynamics(config)
        self.basis = dyn.basis
        self.n_ef, self.n_z = dyn.n_ef, dyn.n_z
        self._nb = 2 * self.n_ef
        self.n_base = dyn.n                              # (alpha, alpha', z)
        self.n_freq = c.n_freq                           # tracked fundamentals: states after z ...
        self.n_rate = c.n_freq if c.sigma_omega_rate > 0 else 0     # ... and their rates after them
        self.n_static = c.n_static                       # marker offsets, residual frame: last
        self.static_start = self.n_base + self.n_freq + self.n_rate
        self.n_state = self.static_start + self.n_static
        self._nf = self.n_state if c.method == "augmented" else self._nb
        G = dyn.G_omega[:, self._nb:, self._nb:]
        self._Gf = np.ascontiguousarray(G[: self.n_freq])    # d Omega / d omega of the tracked ones
        self.frequency_generators = self._Gf
        r, phi = np.asarray(c.marker_r_mm), np.asarray(c.marker_phi)
        # The measurement model: Eq. (7), u(r, phi) = psi(r, phi)^T alpha, at the measurement
        # points is Eq. (2), y = H x + v, with H = [Psi(r_m, phi_m), 0] (only alpha is seen).
        self.psi_markers = eigenfunctions_at(self.basis, r, phi)[0]   # (n_markers, N_EF)
        # With static states (marker offsets, a residual frame) the measured deflection is
        # psi^T alpha + the marker's offset + the frame's offset and tilts: H acts on the
        # columns (alpha, static states), ``measurement_columns``.
        self.measurement_columns = np.concatenate([np.arange(self.n_ef),
                                                   self.static_start + np.arange(self.n_static)])
        self.H_markers = self._static_rows(self.psi_markers, r, phi)  # (n_markers, N_EF + n_static)
        self.readout_index = readout_index(c, self.n_state)            # what a point's deflection reads
        self.H = self.H_markers[list(c.measurement)]                  # (n_measurement, N_EF + n_static)
        self.measurement_variance = c.sigma_v_mm**2
        self.gate_threshold = kalman.gate_threshold(c.gate_probability) if c.gate_probability is not None else None
        # Setpoints, Eq. (12) solved for p: p^S = W_acc a'' + W_vel a' + W_pos a.
        # Eq. (12) is projected onto the modes by Psi^+ (as the reduced system (14) is) and
        # then solved for p with b = Psi^+ X: p^S = b^+ Psi^+ (rho Psi a'' + d Psi a' - mu Psi_mu a).
        # Solving Eq. (12) with X^+ directly would return gamma p for a motion of the model
        # itself, gamma = |proj_Psi X|^2 / |X|^2 < 1 whenever X is not in the range of Psi
        # (uniform pressure is not): a systematic under-estimate of the excitation.
        col = dyn.colloc
        Psi_p = np.linalg.pinv(col.Psi)
        Wp = np.linalg.pinv(Psi_p @ col.X) @ Psi_p
        self._W_acc = c.rho * Wp @ col.Psi
        self._W_vel = c.d * Wp @ col.Psi
        self._W_pos = -c.mu * Wp @ col.Psi_mu
        if self.backend == "numba":
            nc = self.measurement_columns.size
            self._ws = kernel.Workspace(self.n_state, self._nb, self.H.shape[0], nc, self.H.shape[0])
            self._cols = self.measurement_columns
            self._Hc = np.ascontiguousarray(self.H)
            self._Hm = np.ascontiguousarray(self.H_markers)
            self._blocks: dict[int, tuple] = {}
            self._used = np.zeros(self.H.shape[0], bool)
            self._rejected = np.zeros(self.H.shape[0], bool)
            self._read = (np.empty(c.n_markers), np.empty(c.n_markers), kernel.Workspace(
                self.n_state, self._nb, 1, nc, c.n_markers).G)
        self.reset()

    def _static_rows(self, psi: np.ndarray, r: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """The read-out rows ``[psi, static]`` of points: a measurement marker's own offset state,
        and the residual frame's offset and tilts ``[1, x / a, y / a]`` at every point."""
        c = self.config
        rows = [psi]
        if c.rest_offsets:
            off = np.zeros((psi.shape[0], len(c.measurement)))
            if psi.shape[0] == c.n_markers:
                for j, m in enumerate(c.measurement):
                    off[m, j] = 1.0
            rows.append(off)
        if c.frame_states:
            a = c.radius_mm
            rows.append(np.column_stack([np.ones(r.size), r * np.cos(phi) / a, r * np.sin(phi) / a]))
        return np.ascontiguousarray(np.hstack(rows))

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the prior before any measurement."""
        c = self.config
        w = np.sqrt(c.mu / c.rho) * self.basis.k
        force = c.initial_std_mm * c.mu * self.basis.k[0] ** 2
        self.omega_ref = np.array(c.omegas)
        std = np.concatenate([np.full(self.n_ef, c.initial_std_mm), c.initial_std_mm * w, np.full(self.n_z, force),
                              self._frequency_prior_std(), np.full(self.n_static, c.static_std_mm)])
        self._prior_std = std
        self.x = np.zeros(self.n_state)
        self.P = np.diag(std[: self._nf] ** 2)
        self.acquisitions: list = []                    # (t, Fundamentals) of each acquisition
        self.n_restarts = 0                             # restarts of the excitation's states
        self.restart_times: list = []                   # t of each restart of the excitation's states
        self.reinit_times: list = []                    # t of the last update before each re-initialisation
        self.gaps: list = []                            # times of the last update before each long pause
        self._acq_t: list[float] = []
        self._acq_u: list[np.ndarray] = []
        self._acquired = {"cardiac": c.acquire_s is None, "respiratory": c.acquire_s is None or not c.respiratory}
        self._last_try = -np.inf
        self._xb, self._Pb = np.empty_like(self.x), np.empty_like(self.P)   # the prior's buffers
        self.t: float | None = None
        self.log_likelihood = 0.0
        self.n_nan = 0
        self.n_updates = 0
        self._cached: tuple[float, np.ndarray, np.ndarray] | None = None
        self._fit = (
            SlidingFourierFit(c.n_te, c.n_tp, c.omega, c.setpoint_window_s) if c.method == "setpoint" else None
        )
        self._t_first: float | None = None

    @property
    def n_measurement(self) -> int:
        return self.H.shape[0]

    def _check_time(self, t) -> float:
        t = float(t)
        if not np.isfinite(t):
            raise ValueError(f"t must be finite, got {t!r}")
        if self.t is not None and t < self.t:
            raise ValueError(f"t={t!r} s is before the last update at t={self.t!r} s: timestamps must not go backwards")
        return t

    def _prior(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Prediction of ``(x, P)`` to time ``t`` (cached for the next update)."""
        if self._cached is not None and self._cached[0] == t:
            return self._cached[1], self._cached[2]
        if self.t is None:
            x, P = self.x, self.P
        elif t - self.t > self.config.max_gap_s:          # across a long pause: the prior (see reinitialise)
            x, P = self._gap_prior()
        elif self.backend == "numba" and self._blocks_for(t - self.t) is not None:
            Bd, C, D, Q = self.kernel_blocks(t - self.t)
            if self.n_freq:
                D = D.copy()
                self.fill_frequency_columns(D, t - self.t, self.x)
            x, P = self._xb, self._Pb
            x[:] = self.x
            P[:] = self.P
            ws = self._ws
            kernel.predict(x, P, self._nf, Bd, C, D, Q, ws.U, ws.V, ws.T, ws.Pg, ws.xg, ws.iw, ws.dw, ws.ch)
        else:
            Phi, Q = self._dense_transition(t - self.t)
            x, P = kalman.predict(self.x, self.P, Phi, Q)
        self._cached = (t, x, P)
        return x, P

    def _blocks_for(self, dt: float):
        """The kernel's blocks, or None after switching to the numpy path for good (a transition
        without the block structure: collocation points so ill-placed that the modes couple)."""
        try:
            return self.kernel_blocks(dt)
        except ValueError as e:
            if "block-structured" not in str(e):
                raise
            self.backend = "numpy"
            return None

    def _omegas(self):
        """The fundamentals of the transition tables: the config's (exactly) until tracking or
        an acquisition moves them."""
        om = (float(self.omega_ref[0]), float(self.omega_ref[1]))
        return None if om == self.dynamics.omegas else om

    def kernel_blocks(self, dt: float):
        """The transition's blocks in the kernel's layout and ``Q``, for a step ``dt`` at the
        current reference fundamentals (cached); a ValueError when the transition lacks the
        block structure. With tracked frequencies, ``C`` and ``D`` cover ``g = (z, d_omega)``
        (the frequency states are random walks; their columns of ``D`` are left zero here and
        filled per step by :meth:`fill_frequency_columns`) and ``Q`` adds their noise."""
        key = (self.dynamics.key(dt), *self.dynamics._okey(self._omegas()))
        hit = self._blocks.get(key)
        if hit is None:
            Phi, Q = self.dynamics.discretize(dt, self._omegas())
            Bd, C, D = kernel.kernel_blocks(Phi, self._nb)
            if self.n_state > self.n_base:
                nf, nz = self.n_state - self.n_base, self.n_z
                F_f, Q_f = self._extra_dynamics(dt)
                C = np.ascontiguousarray(np.hstack([C, np.zeros((self._nb, nf))]))
                D = np.block([[D, np.zeros((nz, nf))], [np.zeros((nf, nz)), F_f]])
                Q = np.block([[Q, np.zeros((self.n_base, nf))], [np.zeros((nf, self.n_base)), Q_f]])
            hit = (Bd, C, D, np.ascontiguousarray(Q[: self._nf, : self._nf]))
            if len(self._blocks) >= 256:
                self._blocks.pop(next(iter(self._blocks)))
            self._blocks[key] = hit
        return hit

    def fill_frequency_columns(self, D: np.ndarray, dt: float, x: np.ndarray) -> None:
        """The extended Kalman filter's Jacobian: ``z+ = D(omega) z`` moves with each tracked
        fundamental by ``dt G_i D z`` (``G_i = d Omega / d omega_i``), evaluated at the
        posterior ``x``; written into the frequency columns of ``D`` (in place)."""
        nb, nz = self._nb, self.n_z
        Dz = D[:nz, :nz] @ x[nb : nb + nz]
        for i in range(self.n_freq):
            g = self._Gf[i] @ Dz
            D[:nz, nz + i] = dt * g
            if self.n_rate:                              # the rate's effect within the step
                D[:nz, nz + self.n_freq + i] = 0.5 * dt * dt * g

    def _frequency_prior_std(self) -> np.ndarray:
        c = self.config
        std = c.omega_std * self.omega_ref[: self.n_freq]
        if self.n_rate:                                   # a rate of 2 % of the frequency per second
            std = np.concatenate([std, 0.02 * self.omega_ref[: self.n_freq]])
        return std

    def _frequency_dynamics(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Transition and noise of the frequency states: random walks, or with rates
        ``[[1, dt], [0, 1]]`` and the integrated random walk's noise."""
        c, nf = self.config, self.n_freq
        qw = c.sigma_omega**2 * dt
        if not self.n_rate:
            return np.eye(nf), qw * np.eye(nf)
        qa = c.sigma_omega_rate**2
        F = np.block([[np.eye(nf), dt * np.eye(nf)], [np.zeros((nf, nf)), np.eye(nf)]])
        Q = np.block([[(qw + qa * dt**3 / 3) * np.eye(nf), qa * dt**2 / 2 * np.eye(nf)],
                      [qa * dt**2 / 2 * np.eye(nf), qa * dt * np.eye(nf)]])
        return F, Q

    def _extra_dynamics(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Transition and noise of the states after the model's: the frequency states, then the
        static states (constants, or random walks of ``sigma_static``)."""
        n_s = self.n_static
        F, Q = self._frequency_dynamics(dt) if self.n_freq else (np.zeros((0, 0)), np.zeros((0, 0)))
        if not n_s:
            return F, Q
        qs = self.config.sigma_static**2 * dt
        k = F.shape[0]
        F2, Q2 = np.eye(k + n_s), np.zeros((k + n_s, k + n_s))
        F2[:k, :k], Q2[:k, :k] = F, Q
        Q2[k:, k:] = qs * np.eye(n_s)
        return F2, Q2

    def _dense_transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``(Phi, Q)`` of the whole state (the numpy path): the model's, extended by the
        frequency states (and their Jacobian columns) and the static states."""
        Phi, Q = self.dynamics.discretize(dt, self._omegas())
        if self.n_state == self.n_base:
            return Phi, Q
        n, nb, nz = self.n_state, self._nb, self.n_z
        nf = n - self.n_base
        F_f, Q_f = self._extra_dynamics(dt)
        Phi_x = np.zeros((n, n))
        Phi_x[: self.n_base, : self.n_base] = Phi
        Phi_x[self.n_base :, self.n_base :] = F_f
        if self.n_freq:
            D = np.zeros((nz + nf, nz + nf))
            D[:nz, :nz] = Phi[nb:, nb:]
            self.fill_frequency_columns(D, dt, self.x)
            Phi_x[nb : self.n_base, self.n_base :] = D[:nz, nz:]
        Q_x = np.zeros((n, n))
        Q_x[: self.n_base, : self.n_base] = Q
        Q_x[self.n_base :, self.n_base :] = Q_f
        return Phi_x, Q_x

    # -------------------------------------------------------------- interface
    def update(self, u, mask, t: float) -> StepReport:
        """Filter step with the measured deflections ``u`` at time ``t``.

        Parameters
        ----------
        u : array_like of shape (n_measurement,)
            Measured deflections at the measurement points, mm. NaN counts as missing.
        mask : array_like of bool, shape (n_measurement,), or None
            Which measurements are available (None: all that are not NaN).
        t : float
            Time, s; not before the previous update.
        """
        t = self._check_time(t)
        if self.t is not None and t - self.t > self.config.max_gap_s:
            self.reinitialise()
        u = np.asarray(u, dtype=np.float64)
        m = self.n_measurement
        if u.shape != (m,):
            raise ValueError(f"u must have shape ({m},) (one value per measurement point), got {u.shape}")
        if mask is None:
            mask = np.ones(m, bool)
        else:
            mask = np.asarray(mask)
            if mask.shape != (m,):
                raise ValueError(f"mask must have shape ({m},), got {mask.shape}")
            mask = mask.astype(bool)
        nan = np.isnan(u)
        n_nan = int((nan & mask).sum())
        offered = mask & ~nan
        if np.isinf(u[offered]).any():
            raise ValueError("u contains infinite values")
        x_prior, P_prior = self._prior(t)
        if self.backend == "numba":
            x, P = self._xb, self._Pb
            if x_prior is not x:          # the first update: no prediction was made into the buffers
                x[:] = x_prior
                P[:] = P_prior
            ws = self._ws
            n_used, ll, nis = kernel.update(
                x, P, self._nf, u, offered, self._Hc, self._cols, self.measurement_variance,
                0.0 if self.gate_threshold is None else self.gate_threshold, self._used, self._rejected, ws.Wt, ws.Hs, ws.Pc, ws.S,
                ws.y, ws.idx, ws.iw, ws.dw, ws.ch)
            if n_used < 0:
                raise np.linalg.LinAlgError(kalman.NOT_POSITIVE_DEFINITE)
            used, rejected = self._used.copy(), self._rejected.copy()
        else:
            x, P, inn = kalman.update(x_prior, P_prior, u, self._H_numpy(), self.measurement_variance,
                                      offered=offered, gate=self.gate_threshold)
            used, rejected, ll, nis = inn.used, inn.rejected, inn.log_likelihood, inn.nis
        if self._fit is not None:
            self._reconstruct_excitation(x, t)
        if self.backend == "numba":   # the posterior becomes the state, the old state the next prior's buffers
            self._xb, self._Pb = self.x, self.P
        self.x, self.P, self._cached = x, P, None
        if self._t_first is None:
            self._t_first = t
        self.t = t
        if self.n_freq:
            self._rebin()
        if not all(self._acquired.values()):
            self._acquire(t, np.where(offered & used, u, np.nan) if self.gate_threshold is not None else
                          np.where(offered, u, np.nan))
        self.log_likelihood += ll
        self.n_nan += n_nan
        self.n_updates += 1
        return StepReport(t, used, rejected, n_nan, ll, nis)

    # ---------------------------------------------------------- frequencies
    @property
    def omegas(self) -> np.ndarray:
        """The fundamentals (cardiac, respiratory) now, rad/s: the reference plus the tracked
        deviations (the respiratory one is 0 without a respiratory series)."""
        om = self.omega_ref.copy()
        om[: self.n_freq] += self.x[self.n_base : self.n_base + self.n_freq]
        if not self.config.respiratory:
            om[1] = 0.0
        return om

    @property
    def omegas_std(self) -> np.ndarray:
        """Their standard deviations, rad/s (0 when not tracked)."""
        out = np.zeros(2)
        if self.n_freq:
            idx = np.arange(self.n_base, self.n_base + self.n_freq)
            out[: self.n_freq] = np.sqrt(np.maximum(self.P[idx, idx], 0.0))
        return out

    def _gap_prior(self) -> tuple[np.ndarray, np.ndarray]:
        """The state after a long pause: the dynamic states' prior, the static states' estimates."""
        keep = slice(self.static_start, self._nf)
        std = self._prior_std.copy()
        std[self.n_base : self.static_start] = self._frequency_prior_std()
        x = np.zeros_like(self.x)
        P = np.zeros_like(self.P)
        idx = np.arange(self._nf)
        P[idx, idx] = std[: self._nf] ** 2
        x[keep], P[keep, keep] = self.x[keep], self.P[keep, keep]
        return x, P

    def reinitialise(self) -> None:
        """After a pause longer than ``max_gap_s``: the dynamic states back to their prior (in
        place), the static states and the fundamentals kept; the next update starts there
        without a prediction. Recorded in :attr:`gaps`."""
        c = self.config
        x, P = self._gap_prior()
        self.x[:], self.P[:] = x, P
        if self._fit is not None:
            self._fit = SlidingFourierFit(c.n_te, c.n_tp, c.omega, c.setpoint_window_s)
        # a search for the fundamentals still due starts again after the pause (a spectrum
        # across it means nothing)
        self._acq_t, self._acq_u = [], []
        self._t_first = None
        self.gaps.append(self.t)
        self.reinit_times.append(self.t)
        self.t = None
        self._cached = None

    def prior(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The prediction of the filter's state to time ``t`` >= the last update: ``(x, P)``
        (copies), what the next update at ``t`` starts from."""
        x, P = self._prior(self._check_time(t))
        return x.copy(), P.copy()

    def transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``(Phi, Q)`` of the whole state over a step ``dt`` from the current posterior: the
        transition the next prediction uses (with tracked frequencies, the extended filter's
        Jacobian at the current deviations). The ``augmented`` method only."""
        if self.config.method != "augmented":
            raise ValueError("the transition of the whole state exists for the augmented method only")
        return self._dense_transition(float(dt))

    def _rebin(self) -> None:
        """Move the reference fundamentals to the estimate when a tracked deviation leaves its
        bin (``omega_bin``, relative to the cardiac fundamental): the transition tables follow,
        the oscillators' phases are untouched. The fundamentals are kept in their
        physiological bands (a filter that lost lock cannot run away)."""
        half = 0.5 * self.config.omega_bin * self.omega_ref[0]
        bands = (CARDIAC_BAND_HZ, RESPIRATORY_BAND_HZ)
        for i in range(self.n_freq):
            j = self.n_base + i
            if abs(self.x[j]) > half:
                lo, hi = 2 * np.pi * 0.8 * bands[i][0], 2 * np.pi * 1.2 * bands[i][1]
                self.omega_ref[i] = float(np.clip(self.omega_ref[i] + self.x[j], lo, hi))
                self.x[j] = 0.0

    def _acquire(self, t: float, u: np.ndarray) -> None:
        """Buffer the measurements until the fundamentals can be found, then find them
        (:meth:`acquire`)."""
        self._acq_t.append(t)
        self._acq_u.append(np.array(u, dtype=np.float64))
        if t >= self.next_acquisition:
            self.acquire(t, np.array(self._acq_t), np.array(self._acq_u))

    @property
    def next_acquisition(self) -> float:
        """When the fundamentals are next looked for, s (inf when they are found or given):
        ``acquire_s`` after the first update for the cardiac one, ``RESPIRATION_ACQUIRE_S`` for
        the respiratory one (breathing needs more periods), then every second until found."""
        if all(self._acquired.values()):
            return np.inf
        if self._t_first is None:
            return np.inf
        c = self.config
        due = []
        if not self._acquired["cardiac"]:
            due.append(c.acquire_s)
        if not self._acquired["respiratory"]:
            due.append(max(c.acquire_s, RESPIRATION_ACQUIRE_S))
        return max(self._t_first + min(due), self._last_try + 1.0)

    def acquire(self, t: float, ts: np.ndarray, us: np.ndarray) -> None:
        """Find the fundamentals in the measurements ``us`` (F, n_measurement) at times ``ts``
        (all so far) and restart the oscillators there (:meth:`_restart_excitation`)."""
        c = self.config
        self._last_try = t
        span = t - self._t_first
        need_c = not self._acquired["cardiac"] and span >= c.acquire_s
        need_r = not self._acquired["respiratory"] and span >= max(c.acquire_s, RESPIRATION_ACQUIRE_S)
        if not (need_c or need_r):
            return
        try:
            found = find_fundamentals(ts, us)
        except ValueError:
            return                                      # too little data yet: later
        self.acquisitions.append((t, found))
        new = self.omega_ref.copy()
        if need_c:
            new[0] = 2 * np.pi * found.cardiac_hz
            self._acquired["cardiac"] = True
        if need_r and (found.respiratory_hz is not None or span >= 2 * RESPIRATION_ACQUIRE_S):
            if found.respiratory_hz is not None:
                new[1] = 2 * np.pi * found.respiratory_hz
            self._acquired["respiratory"] = True
        if all(self._acquired.values()):
            self._acq_t, self._acq_u = [], []
        if not np.array_equal(new, self.omega_ref):
            self._restart_excitation(new)

    def _restart_excitation(self, omega_ref: np.ndarray) -> None:
        """New reference fundamentals: the oscillator and frequency states back to their prior
        (the filter learns the series again at the new frequencies), the modes kept."""
        self.omega_ref = np.asarray(omega_ref, dtype=np.float64)
        self.n_restarts += 1
        self.restart_times.append(self.t)
        nb = self._nb
        self.x[nb:] = 0.0
        if self._nf > nb:
            self.P[nb:, :] = 0.0
            self.P[:, nb:] = 0.0
            std = self._prior_std.copy()
            std[self.n_base : self.static_start] = self._frequency_prior_std()
            idx = np.arange(nb, self._nf)
            self.P[idx, idx] = std[nb : self._nf] ** 2
        self._cached = None

    def _reconstruct_excitation(self, x: np.ndarray, t: float) -> None:
        """The setpoint method: fit Eq. (13) and write the fitted series into ``x[z]``."""
        n, nb = self.n_ef, self._nb
        period = 2 * np.pi / self.config.omega
        if self._t_first is None:
            self._t_first = t
        warm = t - self._t_first >= self.config.setpoint_warmup_periods * period
        if warm and self.t is not None and 0 < t - self.t <= 0.1 * period:
            dt = t - self.t
            a0, v0 = self.x[:n], self.x[n:nb]
            a1, v1 = x[:n], x[n:nb]
            acc = (v1 - v0) / dt
            setpoint = self._W_acc @ acc + self._W_vel @ (0.5 * (v0 + v1)) + self._W_pos @ (0.5 * (a0 + a1))
            self._fit.add(t - 0.5 * dt, setpoint)
        x[nb:] = coefficients_to_state(self._fit.coefficients(), t, self.config.omega)

    def estimate(self, t: float, *, return_std: bool = False):
        """Prediction step: deflections at all markers at time ``t`` >= the last update.

        Returns
        -------
        mean : ndarray of shape (n_markers,)
            mm; with ``return_std``, also the standard deviation of the same shape.
        """
        if self.backend == "numba" and return_std:
            x, P = self._prior(self._check_time(t))
            mean, std, G = self._read
            ws = self._ws
            kernel.readout(x, P, self._Hm, self._cols, mean, std, G, ws.Pcc, ws.iw, ws.dw, ws.ch)
            return mean.copy(), std.copy()
        return self.deflection_at(self.H_markers, t, return_std=return_std)

    def _H_numpy(self) -> np.ndarray:
        """H for the numpy path's update (which acts on the leading states): on ``alpha`` alone,
        or dense over the filter's states when there are static states."""
        if not self.n_static:
            return self.H
        Hd = np.zeros((self.H.shape[0], self._nf))
        Hd[:, self.measurement_columns] = self.H
        return Hd

    def deflection_at(self, rows: np.ndarray, t: float | None = None, *, return_std: bool = True):
        """Deflection for precomputed read-out rows: eigenfunction values ``psi`` (P, N_EF) (see
        ``basis.values``: the membrane's deflection, Eq. (7)), or rows of :attr:`H_markers`
        (P, N_EF + n_static: the deflection a marker's measurement would show)."""
        if t is None:
            x, P = self.x, self.P
        else:
            x, P = self._prior(self._check_time(t))
        rows = np.asarray(rows)
        cols = self.measurement_columns if rows.shape[-1] == self.measurement_columns.size else np.arange(self.n_ef)
        mean = rows @ x[cols]
        if not return_std:
            return mean
        return mean, modal_std(rows, P[np.ix_(cols, cols)])

    def deflection(self, r, phi, t: float | None = None):
        """Deflection mean and standard deviation at points ``(r, phi)``, Eq. (7).

        Parameters
        ----------
        r, phi : array_like of shape (P,)
            Polar membrane coordinates, mm and rad (``r <= radius_mm``).
        t : float, optional
            Time (>= the last update); default the time of the last update (posterior).

        Returns
        -------
        mean, std : ndarray of shape (P,), mm
        """
        r = np.atleast_1d(np.asarray(r, dtype=np.float64))
        if np.any(~np.isfinite(r) | (r < 0) | (r > self.config.radius_mm)):
            raise ValueError(f"r must lie in [0, radius_mm={self.config.radius_mm}]")
        return self.deflection_at(self.basis.values(r, phi), t)

    def mesh(self, n_rings: int = 12, n_sectors: int = 48, t: float | None = None):
        """Deflection on a triangulated disk (see :func:`estimator.model.disk_mesh`).

        Returns
        -------
        xy : ndarray of shape (V, 2)
        faces : ndarray of int, shape (T, 3)
        mean, std : ndarray of shape (V,), mm
        """
        xy, faces = disk_mesh(self.config.radius_mm, n_rings, n_sectors)
        r, phi = np.hypot(xy[:, 0], xy[:, 1]), np.arctan2(xy[:, 1], xy[:, 0])
        mean, std = self.deflection_at(self.basis.values(r, phi), t)
        return xy, faces, mean, std

    def excitation(self, t: float | None = None) -> np.ndarray:
        """Reconstructed time parts ``p_i(t)`` of shape (N_TE,), Eq. (10)."""
        x = self.x if t is None else self._prior(self._check_time(t))[0]
        return self.dynamics.readout @ x[self._nb : self.n_base]

    def fourier_coefficients(self) -> np.ndarray:
        """Current ``theta`` of shape (N_TE, 2 N_TP + 1), ``(c, a_1, b_1, ...)`` of Eq. (10)."""
        t = 0.0 if self.t is None else self.t
        if self.config.respiratory or self.n_freq or self.config.acquire_s is not None:
            raise ValueError("Fourier coefficients in the paper's form exist for one series at its fixed, given "
                             "frequency only")
        return state_to_coefficients(self.x[self._nb : self.n_base], t, self.config.omega, self.config.n_te)
