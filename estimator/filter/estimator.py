"""The model-based motion estimator: the paper's ``update`` / ``estimate`` interface (IV-C).

:class:`MembraneEstimator` holds the filter state of one membrane: it predicts, updates and reads
out; it never drives a run (the frame loops of :mod:`estimator.filter.loop` and
:mod:`estimator.filter.compiled` drive it, and the decisions taken while a run runs, such as finding
the fundamentals, are :mod:`estimator.online`'s). Each frame::

    prior = est.estimate(t_k)                  # prediction step: deflections at all markers
    report = est.update(u_k, mask_k, t_k)      # filter step with the available measurements

or both in one call, ``prior, report = est.step(u_k, mask_k, t_k)``: the same numbers, and
with the compiled kernel one compiled call a frame.

``estimate`` does not change the filter; it caches the prediction it made so that an
``update`` at the same time reuses it. Deflection mean and standard deviation at any
point ``(r, phi)`` and on a mesh of the disk are available at any time >= the last update.

Excitation reconstruction (``config.method``): ``'augmented'`` estimates the excitation's
oscillator states jointly with the modes; ``'setpoint'`` is the paper's method
(:class:`estimator.filter.setpoint.SetpointReconstruction`, held). The transitions are a held
:class:`estimator.filter.transition.TransitionTables`; the tracked fundamentals' reference and
its grid (:meth:`MembraneEstimator.rebin`) are the filter's own.

Longer than 450 lines: the class is the filter's state and every operation on it (steps, pauses,
the tracked reference, the restarts an acquisition asks for, the read-out); each part is short
and a split would hand the state to a second object.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.units import hz_to_rad_s
from estimator.filter import kalman, kernel
from estimator.filter.readout import modal_std, readout_index, readout_rows
from estimator.filter.setpoint import SetpointReconstruction
from estimator.filter.transition import StateLayout, TransitionTables
from estimator.model.blocks import NotBlockStructured
from estimator.model.bounds import CARDIAC_BAND_HZ, RESPIRATORY_BAND_HZ
from estimator.model.config import MembraneConfig
from estimator.model.dynamics import MembraneDynamics
from estimator.model.excitation import state_to_coefficients
from estimator.model.modes import disk_mesh, eigenfunctions_at

__all__ = ["BACKENDS", "MembraneEstimator", "StepReport", "choose_backend", "modal_std", "readout_index"]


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


BACKENDS = ("numba", "numpy")


def choose_backend(backend: str | None) -> str:
    """``'numba'`` (the compiled kernel of :mod:`estimator.filter.kernel`) when available, else ``'numpy'``."""
    if backend is None:
        return "numba" if kernel.HAVE_NUMBA else "numpy"
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "numba" and not kernel.HAVE_NUMBA:
        raise ValueError("backend 'numba' asked for, but numba is not installed (pip install numba)")
    return backend


class MembraneEstimator:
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
    omega_ref : ndarray of shape (2,)
        The transition's reference fundamentals (cardiac, respiratory), rad/s; the compiled run
        moves it in place when a tracked deviation leaves its bin.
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
    gaps, reinit_times : list of float
        The time of the last update before each long pause, and before each re-initialisation
        (a pause, or a reset the run asked for).
    """

    #: A tracked deviation moves the reference when it passes this many bins (``omega_bin``):
    #: with the reference on a fixed grid of bins, a deviation that hovers at a bin's edge does
    #: not move it back and forth (each move is a return to Python and, on a grid point not yet
    #: visited, new transition tables).
    REBIN_AT_BINS = 0.75

    def __init__(self, config: MembraneConfig, *, backend: str | None = None):
        self.config = c = config
        self.backend = choose_backend(backend)
        self.dynamics = dyn = MembraneDynamics(config)
        self.basis = dyn.basis
        self.layout = lay = StateLayout.of(config, dyn)
        self.n_ef, self.n_z, self.n_base = lay.n_ef, lay.n_z, lay.n_base       # (alpha, alpha', z)
        self.n_freq, self.n_rate = lay.n_freq, lay.n_rate     # tracked fundamentals, their rates
        self.n_static, self.static_start, self.n_state = lay.n_static, lay.static_start, lay.n_state
        self._nf = lay.n_filtered                         # the filter's states (read every step)
        self.tables = TransitionTables(config, dyn, lay)
        self.frequency_generators = self.tables.frequency_generators
        r, phi = np.asarray(c.marker_r_mm), np.asarray(c.marker_phi)
        # The measurement model: Eq. (7), u(r, phi) = psi(r, phi)^T alpha, at the measurement
        # points is Eq. (2), y = H x + v, with H = [Psi(r_m, phi_m), 0] (only alpha is seen).
        self.psi_markers = eigenfunctions_at(self.basis, r, phi)[0]   # (n_markers, N_EF)
        # With static states (marker offsets, a residual frame) the measured deflection is
        # psi^T alpha + the marker's offset + the frame's offset and tilts: H acts on the
        # columns (alpha, static states), ``measurement_columns``.
        self.measurement_columns = np.concatenate([np.arange(self.n_ef),
                                                   self.static_start + np.arange(self.n_static)])
        self.H_markers = readout_rows(c, self.psi_markers, r, phi)      # (n_markers, N_EF + n_static)
        self.readout_index = readout_index(c, self.n_state)            # what a point's deflection reads
        self.H = self.H_markers[list(c.measurement)]                  # (n_measurement, N_EF + n_static)
        self.measurement_variance = c.sigma_v_mm**2
        self.gate_threshold = kalman.gate_threshold(c.gate_probability) if c.gate_probability is not None else None
        self._setpoint = SetpointReconstruction(c, dyn) if c.method == "setpoint" else None
        if self.backend == "numba":
            nc = self.measurement_columns.size
            self._ws = kernel.Workspace(self.n_state, lay.n_modal, self.H.shape[0], nc, self.H.shape[0])
            self._cols = self.measurement_columns
            self._Hc = np.ascontiguousarray(self.H)
            self._Hm = np.ascontiguousarray(self.H_markers)
            self._used = np.zeros(self.H.shape[0], bool)
            self._rejected = np.zeros(self.H.shape[0], bool)
            ws = self._ws                              # what kernel.step takes after the frame's arrays
            self._step_args = (lay.n_filtered, self._Hm, self._Hc, self._cols, self.measurement_variance,
                               0.0 if self.gate_threshold is None else self.gate_threshold, self._used,
                               self._rejected, ws.offered, ws.U, ws.V, ws.T, ws.Pg, ws.xg, ws.Wt, ws.Hs, ws.Pc,
                               ws.S, ws.y, ws.idx, ws.iw, ws.dw, ws.ch)
            self._read = (np.empty(c.n_markers), np.empty(c.n_markers), kernel.Workspace(
                self.n_state, lay.n_modal, 1, nc, c.n_markers).G)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the prior before any measurement."""
        c = self.config
        self.omega_ref = np.array(c.omegas)
        self._grid_omega = float(self.omega_ref[0])        # the grid of the reference (rebin_step)
        self._prior_std = self._initial_std(c)
        nf = self.layout.n_filtered
        self.x = np.zeros(self.n_state)
        self.P = np.diag(self._prior_std[:nf] ** 2)
        self.reinit_times: list = []
        self.gaps: list = []
        self._xb, self._Pb = np.empty_like(self.x), np.empty_like(self.P)   # the prior's buffers
        self.t: float | None = None
        self.log_likelihood = 0.0
        self.n_nan = 0
        self.n_updates = 0
        self._cached: tuple[float, np.ndarray, np.ndarray] | None = None
        if self._setpoint is not None:
            self._setpoint.restart()
        self._t_first: float | None = None

    def _initial_std(self, c: MembraneConfig) -> np.ndarray:
        """The prior standard deviation of every state under the model ``c``."""
        w = np.sqrt(c.mu / c.rho) * self.basis.k
        force = c.initial_std_mm * c.mu * self.basis.k[0] ** 2
        return np.concatenate([np.full(self.n_ef, c.initial_std_mm), c.initial_std_mm * w, np.full(self.n_z, force),
                               self.tables.frequency_prior_std(self.omega_ref), np.full(self.n_static, c.static_std_mm)])

    def start_segment(self, t: float) -> None:
        """The first update of a segment (the run's start, or after a pause or a reset) is at
        ``t``: the setpoint method's warm-up and a run's acquisition count from there. :meth:`update`
        sets it itself; a loop that steps the state elsewhere (the compiled whole-run kernel) says so."""
        self._t_first = float(t)

    @property
    def segment_start(self) -> float | None:
        """The time of the first update of the current segment (None before it)."""
        return self._t_first

    @property
    def n_measurement(self) -> int:
        return self.H.shape[0]

    @property
    def state_prior_std(self) -> np.ndarray:
        """The prior standard deviation of every state: the first update's, to which a cold restart
        (the oscillators) and a long pause (the dynamic states) go back."""
        return self._prior_std

    # ------------------------------------------------- the tracked fundamentals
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

    def move_reference(self, omega_ref) -> None:
        """Move the transition tables' reference fundamentals (cardiac, respiratory; rad/s), the
        oscillators' phases and the frequency states kept (an external frequency tracker's step)."""
        self.omega_ref = np.array(omega_ref, dtype=np.float64)
        self._grid_omega = float(self.omega_ref[0])
        self._cached = None

    @property
    def rebin_step(self) -> float:
        """The grid of the reference fundamentals, rad/s: ``omega_bin`` times the cardiac
        fundamental the excitation (re)started at (fixed until the next restart, so that the
        tables of a grid point are computed once), taken into the band the reference is kept in
        (a start far outside it, e.g. 1e-29 Hz, made a grid of 1e30 points to the band)."""
        lo, hi = self.rebin_band(0)
        return self.config.omega_bin * min(max(self._grid_omega, lo), hi)

    @property
    def rebin_threshold(self) -> float:
        """The tracked deviation, rad/s, beyond which :meth:`rebin` moves the reference."""
        return self.REBIN_AT_BINS * self.rebin_step

    @staticmethod
    def rebin_band(i: int = 0) -> tuple[float, float]:
        """The band the reference fundamental ``i`` (0 cardiac, 1 respiratory) is kept in, rad/s."""
        band = (CARDIAC_BAND_HZ, RESPIRATORY_BAND_HZ)[i]
        return hz_to_rad_s(0.8 * band[0]), hz_to_rad_s(1.2 * band[1])

    def rebin(self) -> None:
        """Move a reference fundamental when its tracked deviation passes :attr:`rebin_threshold`:
        to the point of the grid (:attr:`rebin_step`) nearest the estimate, the rest of the
        deviation kept as the state, so that the fundamental itself does not move. The transition
        tables follow, the oscillators' phases are untouched. The fundamentals are kept in their
        physiological bands (a filter that lost lock cannot run away)."""
        limit, step = self.rebin_threshold, self.rebin_step
        for i in range(self.n_freq):
            j = self.n_base + i
            if abs(self.x[j]) > limit:
                lo, hi = self.rebin_band(i)
                target = min(max(self.omega_ref[i] + self.x[j], lo), hi)
                ref = min(max(step * math.floor(target / step + 0.5), lo), hi)   # the kernel rounds alike
                self.omega_ref[i] = ref
                self.x[j] = target - ref

    # ----------------------------------------------- restarts (an acquisition's)
    def restart_excitation(self, omega_ref) -> None:
        """New reference fundamentals with the oscillator and frequency states back to their prior
        (the filter learns the series again), the modes kept: a cold restart."""
        self.omega_ref = np.asarray(omega_ref, dtype=np.float64)
        self._grid_omega = float(self.omega_ref[0])
        self._cached = None
        nb, nf = self.layout.n_modal, self.layout.n_filtered
        self.x[nb:] = 0.0
        if nf > nb:
            self.P[nb:, :] = 0.0
            self.P[:, nb:] = 0.0
            std = self._prior_std.copy()
            std[self.n_base : self.static_start] = self.tables.frequency_prior_std(self.omega_ref)
            idx = np.arange(nb, nf)
            self.P[idx, idx] = std[nb:nf] ** 2

    def take_state(self, other: MembraneEstimator, grid_omega: float) -> None:
        """The state of ``other`` (a filter of the same layout re-run over a span, in place: a
        compiled run holds these arrays) and its reference (it may have rebinned on the way, on
        the grid of ``grid_omega``)."""
        self.x[:], self.P[:] = other.x, other.P
        self.omega_ref = other.omega_ref.copy()
        self._grid_omega = float(grid_omega)
        self._prior_std = other.state_prior_std
        self._cached = None

    def switch_model(self, config: MembraneConfig, dynamics: MembraneDynamics | None = None) -> None:
        """The model from here on is ``config`` (of the same layout: a new ``mu``; ``dynamics`` its
        discretisation where one is at hand); the state is kept (the caller takes the new model's,
        :meth:`take_state`)."""
        self.config = config
        self.dynamics = MembraneDynamics(config) if dynamics is None else dynamics
        self.tables = TransitionTables(config, self.dynamics, self.layout)
        self._cached = None

    def move_read_out(self, config: MembraneConfig) -> None:
        """The markers that are not measurements read out at new positions (``config``: this model
        with only their ``marker_r_mm`` / ``marker_phi`` changed): the state and every step are the
        same, only their prior and posterior move (a live run's points of interest placed in the
        plane it found, as :func:`app.pipeline.surfaces.placed_points` does after a whole run)."""
        c = self.config
        meas = list(c.measurement)
        r, phi = np.asarray(config.marker_r_mm, float), np.asarray(config.marker_phi, float)
        if (r.shape != np.shape(c.marker_r_mm) or tuple(config.measurement) != tuple(c.measurement)
                or not np.array_equal(r[meas], np.asarray(c.marker_r_mm)[meas])
                or not np.array_equal(phi[meas], np.asarray(c.marker_phi)[meas])):
            raise ValueError("move_read_out moves the markers that are not measurements, and only those")
        self.psi_markers = eigenfunctions_at(self.basis, r, phi)[0]
        self.H_markers = readout_rows(config, self.psi_markers, r, phi)
        if self.backend == "numba":                   # the kernel's step arguments hold the read-out rows
            self._Hm = np.ascontiguousarray(self.H_markers)
            self._step_args = (self._step_args[0], self._Hm, *self._step_args[2:])
        self.config = config
        self._cached = None

    # ---------------------------------------------------------------- steps
    def _check_time(self, t) -> float:
        t = float(t)
        if not np.isfinite(t):
            raise ValueError(f"t must be finite, got {t!r}")
        if self.t is not None and t < self.t:
            raise ValueError(f"t={t!r} s is before the last update at t={self.t!r} s: timestamps must not go backwards")
        return t

    def kernel_blocks(self, dt: float, omega_ref=None):
        """The transition's blocks in the kernel's layout and ``Q`` for a step ``dt`` at
        ``omega_ref`` (default the current reference; :meth:`TransitionTables.blocks`)."""
        return self.tables.blocks(dt, self.omega_ref if omega_ref is None else omega_ref)

    def _blocks_for(self, dt: float):
        """The kernel's blocks, or None after switching to the numpy path for good (a transition
        without the block structure: collocation points so ill-placed that the modes couple)."""
        try:
            return self.kernel_blocks(dt)
        except NotBlockStructured:
            self.backend = "numpy"
            return None

    def fill_frequency_columns(self, D: np.ndarray, dt: float, x: np.ndarray) -> None:
        """The tracked fundamentals' Jacobian columns of ``D`` at ``x`` (in place)."""
        self.tables.fill_frequency_columns(D, dt, x)

    def transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``(Phi, Q)`` of the whole state over a step ``dt`` from the current posterior: the
        transition the next prediction uses (with tracked frequencies, the extended filter's
        Jacobian at the current deviations). The ``augmented`` method only."""
        if self.config.method != "augmented":
            raise ValueError("the transition of the whole state exists for the augmented method only")
        return self.tables.dense(float(dt), self.omega_ref, self.x)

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
            kernel.predict_from(self.x, self.P, x, P, self._nf, Bd, C, D, Q, ws.U, ws.V, ws.T,
                                ws.Pg, ws.xg, ws.iw, ws.dw, ws.ch)
        else:
            Phi, Q = self.tables.dense(t - self.t, self.omega_ref, self.x)
            x, P = kalman.predict(self.x, self.P, Phi, Q)
        self._cached = (t, x, P)
        return x, P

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
        nf = self._nf
        if self.backend == "numba":
            x, P = self._xb, self._Pb
            if x_prior is not x:          # the first update: no prediction was made into the buffers
                x[:] = x_prior
                P[:] = P_prior
            ws = self._ws
            n_used, ll, nis = kernel.update(
                x, P, nf, u, offered, self._Hc, self._cols, self.measurement_variance,
                0.0 if self.gate_threshold is None else self.gate_threshold, self._used, self._rejected, ws.Wt, ws.Hs,
                ws.Pc, ws.S, ws.y, ws.idx, ws.iw, ws.dw, ws.ch)
            if n_used < 0:
                raise np.linalg.LinAlgError(kalman.NOT_POSITIVE_DEFINITE)
            used, rejected = self._used.copy(), self._rejected.copy()
        else:
            x, P, inn = kalman.update(x_prior, P_prior, u, self._dense_H(), self.measurement_variance,
                                      offered=offered, gate=self.gate_threshold)
            used, rejected, ll, nis = inn.used, inn.rejected, inn.log_likelihood, inn.nis
        if self._setpoint is not None:
            if self._t_first is None:
                self._t_first = t
            self._setpoint.reconstruct(self.x, self.t, x, t, self._t_first)
        self._accept(x, P, t, ll, n_nan)
        return StepReport(t, used, rejected, n_nan, ll, nis)

    def _dense_H(self) -> np.ndarray:
        """H for the numpy path's update (which acts on the leading states): on ``alpha`` alone,
        or dense over the filter's states when there are static states."""
        if not self.n_static:
            return self.H
        Hd = np.zeros((self.H.shape[0], self.layout.n_filtered))
        Hd[:, self.measurement_columns] = self.H
        return Hd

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
        across a long pause and the setpoint method take the two calls.
        """
        tf, last = float(t), self.t
        if (self.backend != "numba" or last is None or not tf >= last or self.config.is_pause(tf - last)
                or self._setpoint is not None):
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
        mean = np.empty(self._Hm.shape[0])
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
        nf = self.layout.n_filtered
        keep = slice(self.static_start, nf)
        std = self._prior_std.copy()
        std[self.n_base : self.static_start] = self.tables.frequency_prior_std(self.omega_ref)
        x = np.zeros_like(self.x)
        P = np.zeros_like(self.P)
        idx = np.arange(nf)
        P[idx, idx] = std[:nf] ** 2
        x[keep], P[keep, keep] = self.x[keep], self.P[keep, keep]
        return x, P

    def reinitialise(self) -> None:
        """After a pause longer than ``max_gap_s`` (or a reset a run asks for): the dynamic states
        back to their prior (in place), the static states and the fundamentals kept; the next
        update starts a new segment there, without a prediction. Recorded in :attr:`gaps`."""
        x, P = self._gap_prior()
        self.x[:], self.P[:] = x, P
        if self._setpoint is not None:
            self._setpoint.restart()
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

    # -------------------------------------------------------------- read-out
    def estimate(self, t: float, *, return_std: bool = False):
        """Prediction step: deflections at all markers at time ``t`` >= the last update.

        Returns
        -------
        mean : ndarray of shape (n_markers,)
            mm; with ``return_std``, also the standard deviation of the same shape.
        """
        if self.backend == "numba":
            x, P = self._prior(self._check_time(t))
            if self.backend == "numba":                # (a prior without the block structure switches for good)
                if not return_std:
                    mean = np.empty(self._Hm.shape[0])
                    kernel.readout_mean(x, self._Hm, self._cols, mean)
                    return mean
                mean, std, G = self._read
                ws = self._ws
                kernel.readout(x, P, self._Hm, self._cols, mean, std, G, ws.Pcc, ws.iw, ws.dw, ws.ch)
                return mean.copy(), std.copy()
        return self.deflection_at(self.H_markers, t, return_std=return_std)

    def deflection_at(self, rows: np.ndarray, t: float | None = None, *, return_std: bool = True):
        """Deflection for precomputed read-out rows: eigenfunction values ``psi`` (P, N_EF) (see
        ``basis.values``: the membrane's deflection, Eq. (7)), or rows of :attr:`H_markers`
        (P, N_EF + n_static: the deflection a marker's measurement would show)."""
        x, P = (self.x, self.P) if t is None else self._prior(self._check_time(t))
        rows = np.asarray(rows)
        cols = self.measurement_columns if rows.shape[-1] == self.measurement_columns.size else np.arange(self.n_ef)
        mean = rows @ x[cols]
        if not return_std:
            return mean
        return mean, modal_std(rows, P[np.ix_(cols, cols)])

    def deflection(self, r, phi, t: float | None = None):
        """Deflection mean and standard deviation at points ``(r, phi)`` (polar membrane
        coordinates, mm and rad, ``r <= radius_mm``; arrays of shape (P,)), Eq. (7), at time
        ``t`` (>= the last update; default the last update's posterior)."""
        r = np.atleast_1d(np.asarray(r, dtype=np.float64))
        if np.any(~np.isfinite(r) | (r < 0) | (r > self.config.radius_mm)):
            raise ValueError(f"r must lie in [0, radius_mm={self.config.radius_mm}]")
        return self.deflection_at(self.basis.values(r, phi), t)

    def mesh(self, n_rings: int = 12, n_sectors: int = 48, t: float | None = None):
        """Deflection on a triangulated disk (:func:`estimator.model.modes.disk_mesh`): ``xy`` (V, 2),
        ``faces`` (T, 3), ``mean`` and ``std`` (V,), mm."""
        xy, faces = disk_mesh(self.config.radius_mm, n_rings, n_sectors)
        r, phi = np.hypot(xy[:, 0], xy[:, 1]), np.arctan2(xy[:, 1], xy[:, 0])
        mean, std = self.deflection_at(self.basis.values(r, phi), t)
        return xy, faces, mean, std

    def excitation(self, t: float | None = None) -> np.ndarray:
        """Reconstructed time parts ``p_i(t)`` of shape (N_TE,), Eq. (10)."""
        x = self.x if t is None else self._prior(self._check_time(t))[0]
        return self.dynamics.readout @ x[self.layout.n_modal : self.n_base]

    def fourier_coefficients(self) -> np.ndarray:
        """Current ``theta`` of shape (N_TE, 2 N_TP + 1), ``(c, a_1, b_1, ...)`` of Eq. (10)."""
        t = 0.0 if self.t is None else self.t
        if self.config.respiratory or self.n_freq or self.config.acquire_s is not None:
            raise ValueError("Fourier coefficients in the paper's form exist for one series at its fixed, given "
                             "frequency only")
        return state_to_coefficients(self.x[self.layout.n_modal : self.n_base], t, self.config.omega, self.config.n_te)
