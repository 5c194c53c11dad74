"""The model-based motion estimator: the paper's ``update`` / ``estimate`` interface (IV-C).

:class:`MembraneEstimator` holds the filter state of one membrane. Each frame::

    prior = est.estimate(t_k)                  # prediction step: deflections at all markers
    report = est.update(u_k, mask_k, t_k)      # filter step with the available measurements

or both in one call, ``prior, report = est.step(u_k, mask_k, t_k)``: the same numbers, and
with the compiled kernel one compiled call a frame.

``estimate`` does not change the filter; it caches the prediction it made so that an
``update`` at the same time reuses it. Deflection mean and standard deviation at any
point ``(r, phi)`` and on a mesh of the disk are available at any time >= the last update.

Excitation reconstruction (``config.method``): ``'augmented'`` estimates the excitation's
oscillator states jointly with the modes; ``'setpoint'`` is the paper's method
(:mod:`estimator.filter.setpoint`).

The estimator is one class assembled from its roles, each a module: filter stepping (here:
state, prior, update, pauses), :mod:`estimator.filter.transition` (the whole state's transition),
:mod:`estimator.online.acquisition` (tracked and acquired fundamentals), :mod:`estimator.filter.setpoint`
(the paper's excitation reconstruction) and :mod:`estimator.filter.readout` (deflections and the
excitation read from the state).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimator.filter import kalman, kernel
from estimator.filter.readout import ReadoutMixin, modal_std, readout_index
from estimator.filter.setpoint import SetpointMixin
from estimator.filter.transition import TransitionMixin
from estimator.model.config import MembraneConfig
from estimator.model.dynamics import MembraneDynamics
from estimator.model.excitation import SlidingFourierFit
from estimator.model.modes import eigenfunctions_at
from estimator.online.acquisition import RESPIRATION_ACQUIRE_S, FrequencyMixin

__all__ = ["MembraneEstimator", "StepReport", "modal_std", "readout_index", "RESPIRATION_ACQUIRE_S"]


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


def _step_report(t, used, rejected, n_nan, log_likelihood, nis) -> StepReport:
    """The :class:`StepReport` of a compiled step, built without the frozen dataclass's per-field
    ``object.__setattr__`` (2 of a step's 30 µs): the object its constructor makes."""
    report = object.__new__(StepReport)
    report.__dict__.update(t=t, used=used, rejected=rejected, n_nan=n_nan, log_likelihood=log_likelihood, nis=nis)
    return report


def choose_backend(backend: str | None) -> str:
    """``'numba'`` (the compiled kernel of :mod:`estimator.filter.kernel`) when available, else ``'numpy'``."""
    if backend is None:
        return "numba" if kernel.HAVE_NUMBA else "numpy"
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "numba" and not kernel.HAVE_NUMBA:
        raise ValueError("backend 'numba' asked for, but numba is not installed (pip install numba)")
    return backend


BACKENDS = ("numba", "numpy")


class MembraneEstimator(TransitionMixin, FrequencyMixin, SetpointMixin, ReadoutMixin):
    """Kalman filter of the collocation membrane model with excitation reconstruction.

    Parameters
    ----------
    config : MembraneConfig
    backend : {'numba', 'numpy'}, optional
        The compiled structured kernel (:mod:`estimator.filter.kernel`, default when numba is
        installed) or the numpy steps of :mod:`estimator.filter.kalman`; the two agree to round-off.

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
        if c.method == "setpoint":
            self._setpoint_weights()
        if self.backend == "numba":
            nc = self.measurement_columns.size
            self._ws = kernel.Workspace(self.n_state, self._nb, self.H.shape[0], nc, self.H.shape[0])
            self._cols = self.measurement_columns
            self._Hc = np.ascontiguousarray(self.H)
            self._Hm = np.ascontiguousarray(self.H_markers)
            self._n_read = self._Hm.shape[0]
            self._blocks: dict[int, tuple] = {}
            self._last_blocks = None               # (dt, reference fundamentals, blocks, dt's key) of the last call
            self._extra_cache: dict[int, tuple] = {}   # the frequency and static states' transition per step
            self._used = np.zeros(self.H.shape[0], bool)
            self._rejected = np.zeros(self.H.shape[0], bool)
            ws = self._ws                              # what kernel.step takes after the frame's arrays
            self._step_args = (self._nf, self._Hm, self._Hc, self._cols, self.measurement_variance,
                               0.0 if self.gate_threshold is None else self.gate_threshold, self._used,
                               self._rejected, ws.offered, ws.U, ws.V, ws.T, ws.Pg, ws.xg, ws.Wt, ws.Hs, ws.Pc,
                               ws.S, ws.y, ws.idx, ws.iw, ws.dw, ws.ch)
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
        self._grid_omega = float(self.omega_ref[0])        # the grid of the reference (FrequencyMixin.rebin_step)
        std = np.concatenate([np.full(self.n_ef, c.initial_std_mm), c.initial_std_mm * w, np.full(self.n_z, force),
                              self._frequency_prior_std(), np.full(self.n_static, c.static_std_mm)])
        self._prior_std = std
        self.x = np.zeros(self.n_state)
        self.P = np.diag(std[: self._nf] ** 2)
        self.acquisitions: list = []                    # (t, Fundamentals) of each acquisition
        self.n_restarts = 0                             # restarts of the excitation's states
        self.restart_times: list = []                   # t of each restart of the excitation's states
        self.restart_learnt_from: list = []             # ... and when what it restarted with began learning
        self.mu_identified: list = []                   # (t, mu, mu found, switched) of each identification
        self.dynamics_before: list = []                 # (t, the dynamics until then) of each switch of mu
        self.reinit_times: list = []                    # t of the last update before each re-initialisation
        self.gaps: list = []                            # times of the last update before each long pause
        self._acq_t: list[float] = []
        self._acq_u: list[np.ndarray] = []              # the measurements used, and those offered (_acq_o)
        self._acq_o: list[np.ndarray] = []
        self._acquired = {"cardiac": c.acquire_s is None, "respiratory": c.acquire_s is None or not c.respiratory}
        self._provisional: str | None = None           # the provisional acquisition: 'taken', 'unclear' or not yet
        self._last_try = {"provisional": -np.inf, "final": -np.inf}     # the acquisitions' last looks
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

    def start_segment(self, t: float) -> None:
        """The first update of a segment (the run's start, or after a pause or a reset) is at
        ``t``: the acquisition of the fundamentals and the setpoint method's warm-up count from
        there. :meth:`update` sets it itself; a loop that steps the state elsewhere (the
        compiled whole-run kernel, :func:`estimator.run.filter_run.run_filter`) says so."""
        self._t_first = float(t)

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
        elif self.config.is_pause(t - self.t):          # across a long pause: the prior (see reinitialise)
            x, P = self._gap_prior()
        elif self.backend == "numba" and self._blocks_for(t - self.t) is not None:
            Bd, C, D, Q = self.kernel_blocks(t - self.t)
            if self.n_freq:
                D = D.copy()
                self.fill_frequency_columns(D, t - self.t, self.x)
            x, P = self._xb, self._Pb
            ws = self._ws
            kernel.predict_from(self.x, self.P, x, P, self._nf, Bd, C, D, Q, ws.U, ws.V, ws.T, ws.Pg, ws.xg, ws.iw,
                                ws.dw, ws.ch)
        else:
            Phi, Q = self._dense_transition(t - self.t)
            x, P = kalman.predict(self.x, self.P, Phi, Q)
        self._cached = (t, x, P)
        return x, P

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
        if self.t is not None and self.config.is_pause(t - self.t):
            self.reinitialise()
        u, mask = self._measurements(u, mask)
        m = u.size
        if self.backend == "numba":                    # one compiled pass
            offered = np.empty(m, bool)
            n_nan = kernel.offered_measurements(u, mask, offered)
            if n_nan < 0:
                raise ValueError("u contains infinite values")
        else:
            nan = np.isnan(u)
            n_nan = int((nan & mask).sum())
            offered = mask & ~nan
            if np.isinf(u).any() and np.isinf(u[offered]).any():     # the usual case costs one pass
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
        self._accept(x, P, t, ll, n_nan)
        if not all(self._acquired.values()):
            self._acquire(t, np.where(offered & used, u, np.nan), np.where(offered, u, np.nan))
        return StepReport(t, used, rejected, n_nan, ll, nis)

    def _measurements(self, u, mask) -> tuple[np.ndarray, np.ndarray]:
        """``u`` (float64) and ``mask`` (bool, None: all) checked against the measurement points,
        contiguous (a strided column of a larger array would compile the kernel once more)."""
        m = self.n_measurement
        u = np.ascontiguousarray(u, dtype=np.float64)
        if u.shape != (m,):
            raise ValueError(f"u must have shape ({m},) (one value per measurement point), got {u.shape}")
        if mask is None:
            return u, np.ones(m, bool)
        mask = np.asarray(mask)
        if mask.shape != (m,):
            raise ValueError(f"mask must have shape ({m},), got {mask.shape}")
        return u, np.ascontiguousarray(mask, dtype=bool)

    def _accept(self, x, P, t: float, ll: float, n_nan: int) -> None:
        """The posterior ``(x, P)`` at ``t`` becomes the state (with the compiled kernel the old
        state becomes the next prior's buffers); a tracked frequency rebins; the counts."""
        if self.backend == "numba":
            self._xb, self._Pb = self.x, self.P
        self.x, self.P, self._cached = x, P, None
        if self._t_first is None:
            self._t_first = t
        self.t = t
        if self.n_freq:
            self.rebin()
        self.log_likelihood += ll
        self.n_nan += n_nan
        self.n_updates += 1

    def step(self, u, mask, t: float) -> tuple[np.ndarray, StepReport]:
        """``estimate(t)`` and then ``update(u, mask, t)`` in one call: the prior deflection at
        every marker, shape (n_markers,), and the update's :class:`StepReport`.

        The same numbers as the two calls. With the compiled kernel, the prediction, the
        read-out and the update are one compiled call on preallocated buffers, which is what
        a frame loop that reads the prior and then updates wants; the first update, a frame
        across a long pause, the setpoint method and a search for the fundamentals still due
        take the two calls.
        """
        tf, last = float(t), self.t
        if (self.backend != "numba" or last is None or not tf >= last or self.config.is_pause(tf - last)
                or self._fit is not None or not all(self._acquired.values())):
            prior = self.estimate(t)
            return prior, self.update(u, mask, t)
        u, mask = self._measurements(u, mask)
        dt = tf - last
        hit = self._blocks_for(dt)
        if hit is None:                        # switched to the numpy path for good
            prior = self.estimate(t)
            return prior, self.update(u, mask, t)
        Bd, C, D, Q = hit
        if self.n_freq:
            D = D.copy()
            self.fill_frequency_columns(D, dt, self.x)
        x, P = self._xb, self._Pb
        mean = np.empty(self._n_read)
        n_used, ll, nis, n_nan = kernel.step(self.x, self.P, x, P, Bd, C, D, Q, u, mask, mean, *self._step_args)
        if n_used < 0:                         # the state is unchanged; the buffers hold no prior
            self._cached = None
            if n_used == -2:
                raise ValueError("u contains infinite values")
            raise np.linalg.LinAlgError(kalman.NOT_POSITIVE_DEFINITE)
        self._accept(x, P, tf, ll, n_nan)
        return mean, _step_report(tf, self._used.copy(), self._rejected.copy(), n_nan, ll, nis)

    # ---------------------------------------------------------------- pauses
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
        self._acq_t, self._acq_u, self._acq_o = [], [], []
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














