"""The estimator's configuration: frozen dataclasses, validated on construction.

:class:`ModelParams` is the model (modes, material, excitation, noise, method);
:class:`MembraneConfig` adds where the markers are. Each default is decided once, here.

Units are mm, s and rad throughout. The material constants ``mu``, ``d``, ``rho`` are
those of Eq. (5) in these units: with ``u`` in mm and ``t`` in s, ``mu / rho`` is a
squared wave speed in mm^2/s^2 and ``d / rho`` a decay rate in 1/s. Only the ratios
matter for the motion; the scale of the force ``f`` (and so of ``sigma_w``,
``sigma_theta``) is that of ``rho * mm / s^2``.

The ``paper`` preset reads the paper's ``mu = 9.5, d = 0.1, rho = 0.08`` with lengths in
cm (``mu / rho`` in cm^2/s^2), i.e. ``mu = 950`` in mm units: wave speed
``sqrt(950 / 0.08) = 109 mm/s`` and ``d / rho = 1.25 1/s``. With ``a = 60 mm`` the
fundamental mode is at 0.70 Hz, close to the excitation at 0.653 Hz.
"""

from __future__ import annotations  # noqa: I001 (one import per line would push the module past 450 lines)

import dataclasses
import json
from dataclasses import dataclass, fields

import numpy as np

from common.units import hz_to_rad_s, period_s
from estimator.model.bounds import (EXCITATION_SHAPES, FREQUENCY_MODES, METHODS, ExcitationShape, FrequencyMode, Method,
                                    OnDivergence, check_params, is_number)

__all__ = ["ModelParams", "MembraneConfig", "METHODS", "FREQUENCY_MODES", "EXCITATION_SHAPES", "PRESETS",
           "PAPER_N_MEASUREMENT", "preset", "choose_measurement_markers", "select_measurement"]

#: The respiratory fundamental a filter starts with when none is given (until acquired), rad/s.
RESPIRATION_GUESS = hz_to_rad_s(0.25)


def _as_tuple(values, name: str) -> tuple[float, ...]:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D sequence, got shape {arr.shape}")
    return tuple(float(v) for v in arr)


@dataclass(frozen=True, kw_only=True)
class ModelParams:
    """The model of Sections III-A and III-B: everything of a config but where the markers are.

    The defaults are the paper's testbed (module docstring) but for the highest angular order:
    ``N = 1`` (9 modes) where the paper has 3 (21 modes, the ``paper`` preset). With about half
    of the markers hidden, the modes that uniform pressure does not drive (every ``n > 0``) are
    held only by the force noise, and where no marker is seen they wander; fewer of them predict
    held-out markers better (measured in ``docs/results.md`` and ``CHANGELOG.md``). The defaults
    are the estimator's; what a *run* defaults to (tracked fundamentals, an acquisition, the frame
    states) is the run plan's (:mod:`app.pipeline.plan`). The parameters files (``--params``) and
    the results' ``params_json`` hold every field.

    Parameters
    ----------
    M, N : int
        Radial mode count and highest angular order: ``N_EF = M (2 N + 1)``.
    mu, d, rho : float
        Material constants of Eq. (5) (see the module docstring for units).
    omega : float
        Fundamental angular frequency of the excitation, rad/s.
    n_te, n_tp : int
        ``N_TE`` spatial excitation functions, ``N_TP`` harmonics in each time part.
    excitation : {'uniform', 'modes'}
        Spatial functions ``X_i``: ``'uniform'`` is uniform pressure followed by the first
        ``n_te - 1`` eigenfunctions; ``'modes'`` the first ``n_te`` eigenfunctions.
    sigma_w : float
        Spectral density (per sqrt(s)) of the white force noise at each collocation point.
        The defaults of the three noise levels (0.5, 0.3 mm, 0.5) were tuned on a simulated
        20 s ``paper`` recording with the vision stage in the loop (benchmarks/evaluate_paper.py).
    sigma_v_mm : float
        Standard deviation of a deflection measurement, mm.
    sigma_theta : float
        Spectral density of the random-walk drift of each excitation oscillator state
        (the Fourier coefficients), force per sqrt(s).
    method : {'setpoint', 'augmented'}
        Excitation reconstruction: the paper's setpoint fit, or oscillators in the state.
    window_s : float or None
        Sliding window of the setpoint fit, s; ``None`` means two periods.
    setpoint_warmup_periods : float
        The setpoint method takes no setpoints during this many periods after the first
        update (the filter's start-up transient).
    initial_std_mm : float
        Prior standard deviation of each modal amplitude at the first update, mm (the
        velocities get ``initial_std_mm`` times the mode's angular frequency, the
        excitation states the force that deflects the fundamental mode by that much).
    gate_probability : float or None
        Chi-square gate: a measurement whose normalised innovation exceeds the
        ``gate_probability`` quantile of chi2(1) is rejected (and reported). ``None``
        disables gating. The default 0.9999 (3.9 sigma) rejects a misidentified marker or a
        grazed one pulled by an instrument; on clean simulated data it rejects 0.01-0.05 % of
        the measurements (benchmarks/robustness.py).
    n_tr : int
        Harmonics of a second, respiratory series in each time part (0: the paper's single
        series). Both series are oscillator states of the augmented filter.
    n_sb : int
        Breathing's modulation of the heartbeat: ``n_sb`` orders of respiratory sidebands
        (``j omega +- l omega_resp``, l = 1..n_sb) of every cardiac harmonic j, as further
        oscillator pairs (an amplitude and phase modulation at the respiratory rate).
    omega_resp : float or None
        Respiratory fundamental, rad/s (needed when ``n_tr > 0`` or ``n_sb > 0``, unless acquired).
    frequency : {'fixed', 'track'}
        ``'fixed'``: the fundamentals are known constants (the paper). ``'track'``: they are
        states of the filter (an extended Kalman filter on the oscillator bank, which is
        linear given the frequencies), random walks of intensity ``sigma_omega``.
    sigma_omega : float
        Random-walk intensity of each tracked fundamental, rad/s per sqrt(s).
    sigma_omega_rate : float
        With a value > 0, each tracked fundamental also has a rate of change as a state, a
        random walk of this intensity (rad/s^2 per sqrt(s)): a drifting rate is followed
        without lag.
    omega_std : float
        Prior standard deviation of each tracked fundamental, relative to it.
    acquire_s : float or None
        Find the fundamentals from the first ``acquire_s`` seconds of measurements
        (:func:`estimator.online.frequency.find_fundamentals`, causal: the filter runs on ``omega``
        until then) and restart the oscillators there (unless the found cardiac fundamental agrees
        with the one tracked: then they are kept); when longer than 3 s, the cardiac one is
        looked for provisionally at 3 s too (:meth:`estimator.online.acquisition.FrequencyMixin.acquire`).
        A restart re-filters the span at the found ones. None: ``omega`` (and ``omega_resp``) as given.
    identify_mu : bool
        At the provisional and the final acquisition ``mu`` is also identified from the span
        (:mod:`estimator.online.material`) and, beyond 10 % of the model's, replaces it (the span re-filtered).
    omega_bin : float
        Relative width of the frequency bins of the transition tables (tracked frequencies
        between bin centres enter to first order through the filter's frequency states).
    rest_offsets : bool
        A static offset of each measurement marker as a filter state: its rest position off
        the membrane's plane (a curved surface, a heart without a rim). Offset states are
        constants with prior ``static_std_mm`` (random walks with ``sigma_static``).
    frame_states : bool
        A residual membrane frame as three filter states: an offset along the normal and two
        tilts (mm at the rim), common to every marker: absorbs a rim plane found slightly off.
    static_std_mm : float
        Prior standard deviation of the offset and frame states, mm.
    sigma_static : float
        Random-walk intensity of the offset and frame states, mm per sqrt(s) (0: constants).
    radius_margin : float or None
        For data without a rim (tracks without a membrane frame): the membrane radius as a
        multiple of the farthest marker's distance from the markers' centre (None: 1.25). On
        a real heart there is no rim; this sets the modes' reach and is worth fitting.
    max_gap_s : float
        A pause in the timestamps longer than this (s) re-initialises the filter: the state
        goes back to its prior (wide), the fundamentals found so far are kept and the static
        states (offsets, frame) keep their estimates. Predicting a membrane's motion across a
        long pause is meaningless, and the exact transition over minutes is not computable.
    on_divergence : {'warn', 'reset', 'stop'}
        What the health monitor (:mod:`estimator.filter.health`) does when the filter diverges
        (innovations far larger than the model expects over a second, a non-finite state or
        covariance, a deflection beyond ``DIVERGED_MM``): record and report it, also
        re-initialise the filter there (as after a long pause), or stop the run with an error.
    """

    M: int = 3
    N: int = 1
    mu: float = 950.0
    d: float = 0.1
    rho: float = 0.08
    omega: float = hz_to_rad_s(0.653)
    n_te: int = 1
    n_tp: int = 5
    excitation: ExcitationShape = "uniform"
    sigma_w: float = 0.5
    sigma_v_mm: float = 0.3
    sigma_theta: float = 0.5
    method: Method = "augmented"
    window_s: float | None = None
    setpoint_warmup_periods: float = 1.0
    initial_std_mm: float = 20.0
    gate_probability: float | None = 0.9999
    n_tr: int = 0
    n_sb: int = 0
    omega_resp: float | None = None
    frequency: FrequencyMode = "fixed"
    sigma_omega: float = 0.05
    sigma_omega_rate: float = 0.01
    omega_std: float = 0.05
    acquire_s: float | None = None
    identify_mu: bool = True
    omega_bin: float = 0.005
    rest_offsets: bool = False
    frame_states: bool = False
    static_std_mm: float = 2.0
    sigma_static: float = 0.0
    radius_margin: float | None = None
    max_gap_s: float = 5.0
    on_divergence: OnDivergence = "warn"

    def __post_init__(self):
        check_params(self, lambda k, v: object.__setattr__(self, k, v))   # frozen: normalised in place

    # derived quantities ---------------------------------------------------------------
    @property
    def n_ef(self) -> int:
        """Number of eigenfunctions ``N_EF = M (2N + 1)``."""
        return self.M * (2 * self.N + 1)

    @property
    def omegas(self) -> tuple[float, float]:
        """The fundamentals a filter starts with, rad/s: ``omega`` and ``omega_resp`` (with a
        respiratory series but no ``omega_resp`` given: :data:`RESPIRATION_GUESS` until acquired;
        without one: 0)."""
        if not self.respiratory:
            return self.omega, 0.0
        return self.omega, self.omega_resp if self.omega_resp is not None else RESPIRATION_GUESS

    def is_pause(self, dt_s):
        """Whether a step of ``dt_s`` seconds (a number or an array) is a pause: longer than
        ``max_gap_s``. The filter starts afresh after a pause and nothing is predicted across
        one; this is the one place the rule is written."""
        if isinstance(dt_s, float):                      # the per-frame path: no array for a number
            return dt_s > self.max_gap_s
        return np.asarray(dt_s) > self.max_gap_s

    @property
    def n_freq(self) -> int:
        """Tracked fundamentals (frequency states of the filter): 0, 1 or 2."""
        return 0 if self.frequency == "fixed" else (2 if self.respiratory else 1)

    @property
    def respiratory(self) -> bool:
        """Whether breathing is part of the excitation (a series, or sidebands)."""
        return self.n_tr > 0 or self.n_sb > 0

    @property
    def n_freq_states(self) -> int:
        """The filter's frequency states: each tracked fundamental, and its rate when
        ``sigma_omega_rate > 0``."""
        return self.n_freq * (2 if self.sigma_omega_rate > 0 else 1)

    @property
    def n_z(self) -> int:
        """Oscillator states ``N_TE (1 + 2 N_TP + 2 N_TR + 4 N_TP N_SB)``."""
        return self.n_te * (1 + 2 * self.n_tp + 2 * self.n_tr + 4 * self.n_tp * self.n_sb)

    @property
    def setpoint_window_s(self) -> float:
        return self.window_s if self.window_s is not None else 2 * period_s(self.omega)

    def replace(self, **changes):
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def with_method(self, method: str, *, omega: float | None = None):
        """A copy for another excitation method: the setpoint method fits one series at a fixed
        frequency (``omega``, default the current one), so it drops tracking, acquisition, a
        respiratory series and static states."""
        if method != "setpoint":
            return self.replace(method=method)
        return self.replace(method="setpoint", frequency="fixed", acquire_s=None, n_tr=0, n_sb=0, omega_resp=None,
                            rest_offsets=False, frame_states=False,
                            omega=self.omega if omega is None else omega)

    def model(self) -> "ModelParams":
        """The model parameters alone (a :class:`ModelParams`, also of a :class:`MembraneConfig`)."""
        return ModelParams(**self.to_dict())

    def to_dict(self) -> dict:
        """The model parameters by field name (what :meth:`from_mapping` reads back)."""
        return {f.name: getattr(self, f.name) for f in fields(ModelParams)}

    def to_json(self) -> str:
        """The model parameters as a JSON object (what ``params_json`` and ``--params`` hold)."""
        return json.dumps(self.to_dict())

    @classmethod
    def from_mapping(cls, values: dict, *, source: str = "parameters") -> "ModelParams":
        """Model parameters from a mapping of field names; unknown names are an error naming them."""
        if not isinstance(values, dict):
            raise ValueError(f"{source}: expected an object of model parameters, got {type(values).__name__}")
        known = {f.name for f in fields(ModelParams)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"{source}: unknown model parameters {unknown}; known: {sorted(known)}")
        try:
            return ModelParams(**values)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{source}: {e}") from None


@dataclass(frozen=True, kw_only=True)
class MembraneConfig(ModelParams):
    """Everything that defines an estimator (the paper's ``init(M, N, N_CP, ...)``): the model
    (:class:`ModelParams`, whose fields it has) and where the markers are.

    Parameters
    ----------
    marker_r_mm, marker_phi : sequence of float, length n_markers
        Polar membrane coordinates of every marker whose deflection is estimated
        (measurement markers and held-out ones), mm and rad.
    measurement : sequence of int
        0-based indices into the markers of the measurement points, in the order of the
        ``u`` and ``mask`` vectors given to ``update``. Default: all markers.
    collocation_r_mm, collocation_phi : sequence of float or None
        Collocation points; ``None`` (default, as in the paper) uses the measurement
        markers. ``N_CP`` is their number.
    radius_mm : float
        Membrane radius ``a``.
    **model
        The fields of :class:`ModelParams`.
    """

    marker_r_mm: tuple[float, ...]
    marker_phi: tuple[float, ...]
    measurement: tuple[int, ...] | None = None
    collocation_r_mm: tuple[float, ...] | None = None
    collocation_phi: tuple[float, ...] | None = None
    radius_mm: float = 60.0

    def __post_init__(self):
        super().__post_init__()
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        if not (is_number(self.radius_mm) and self.radius_mm > 0):
            raise ValueError(f"radius_mm must be a finite number > 0, got {self.radius_mm!r}")
        set_("radius_mm", float(self.radius_mm))
        set_("marker_r_mm", _as_tuple(self.marker_r_mm, "marker_r_mm"))
        set_("marker_phi", _as_tuple(self.marker_phi, "marker_phi"))
        n = len(self.marker_r_mm)
        if n == 0:
            raise ValueError("marker_r_mm: at least one marker is needed")
        if len(self.marker_phi) != n:
            raise ValueError(f"marker_phi has {len(self.marker_phi)} entries, marker_r_mm has {n}")
        r = np.asarray(self.marker_r_mm)
        bad = np.flatnonzero(~np.isfinite(r) | (r < 0) | (r >= self.radius_mm))
        if bad.size:
            raise ValueError(
                f"marker_r_mm: markers {bad.tolist()} have r = {r[bad].round(3).tolist()} mm, "
                f"outside [0, radius_mm={self.radius_mm}) (markers must lie inside the rim)"
            )
        if not np.all(np.isfinite(self.marker_phi)):
            raise ValueError("marker_phi must be finite")
        if self.measurement is None:
            set_("measurement", tuple(range(n)))
        else:
            idx = np.asarray(self.measurement)
            if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
                raise ValueError(f"measurement must be a non-empty sequence of marker indices, got {self.measurement!r}")
            if idx.min() < 0 or idx.max() >= n:
                raise ValueError(f"measurement: indices must be in 0..{n - 1}, got {idx.tolist()}")
            if np.unique(idx).size != idx.size:
                raise ValueError(f"measurement: indices repeat: {idx.tolist()}")
            set_("measurement", tuple(int(i) for i in idx))
        if (self.collocation_r_mm is None) != (self.collocation_phi is None):
            raise ValueError("collocation_r_mm and collocation_phi must be given together")
        if self.collocation_r_mm is not None:
            set_("collocation_r_mm", _as_tuple(self.collocation_r_mm, "collocation_r_mm"))
            set_("collocation_phi", _as_tuple(self.collocation_phi, "collocation_phi"))
            rc = np.asarray(self.collocation_r_mm)
            if len(self.collocation_phi) != rc.size:
                raise ValueError("collocation_r_mm and collocation_phi differ in length")
            if np.any(~np.isfinite(rc) | (rc < 0) | (rc >= self.radius_mm)):
                raise ValueError(f"collocation_r_mm: every point must lie in [0, radius_mm={self.radius_mm})")
        if self.n_cp < self.n_ef:  # cheap, before any matrix is built
            raise ValueError(
                f"collocation points: {self.n_cp} points for M={self.M}, N={self.N}, which has "
                f"N_EF = {self.n_ef} eigenfunctions and needs at least {self.n_ef} collocation points in "
                f"general position (spread over radius and angle): add points or lower M or N"
            )

    @classmethod
    def from_model(cls, model: ModelParams, **geometry) -> "MembraneConfig":
        """A config of ``model`` for the markers (and radius) given as keywords."""
        return cls(**model.to_dict(), **geometry)

    @property
    def n_markers(self) -> int:
        return len(self.marker_r_mm)

    @property
    def n_static(self) -> int:
        """Static states: one offset per measurement marker (``rest_offsets``) and three frame
        states (``frame_states``)."""
        return (len(self.measurement) if self.rest_offsets else 0) + (3 if self.frame_states else 0)

    @property
    def n_cp(self) -> int:
        """Number of collocation points ``N_CP``."""
        return len(self.collocation_r_mm) if self.collocation_r_mm is not None else len(self.measurement)

    def collocation_points(self) -> tuple[np.ndarray, np.ndarray]:
        """``(r, phi)`` of the collocation points, each of shape (N_CP,)."""
        if self.collocation_r_mm is not None:
            return np.asarray(self.collocation_r_mm), np.asarray(self.collocation_phi)
        idx = list(self.measurement)
        return np.asarray(self.marker_r_mm)[idx], np.asarray(self.marker_phi)[idx]


#: Named presets: overrides of the :class:`ModelParams` defaults, which are the paper's
#: testbed (so ``paper`` overrides nothing).
PRESETS: dict[str, dict] = {
    "default": {},
    "paper": {"N": 3},            # the paper's M = N = 3 (Section IV)
}

#: The paper uses 30 measurement (= collocation) points.
PAPER_N_MEASUREMENT = 30


def preset(name: str, **overrides) -> MembraneConfig:
    """A config from a named preset, with markers and any other field given as overrides."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {sorted(PRESETS)}")
    return MembraneConfig(**{**PRESETS[name], **overrides})


def choose_measurement_markers(n_markers: int, n_measurement: int, seed: int = 0) -> tuple[int, ...]:
    """Pick ``n_measurement`` of ``n_markers`` markers at random (the paper's Section IV-C).

    Returns the sorted 0-based indices.
    """
    if not 1 <= n_measurement <= n_markers:
        raise ValueError(f"n_measurement={n_measurement} must be between 1 and the {n_markers} markers")
    rng = np.random.default_rng(seed)
    return tuple(sorted(int(i) for i in rng.choice(n_markers, size=n_measurement, replace=False)))


def select_measurement(n_markers: int, *, markers=None, n_measurement: int | None = None,
                       seed: int = 0) -> tuple[int, ...]:
    """The measurement (collocation) markers of a run: the one place this is decided.

    ``markers`` (explicit 0-based indices) or ``n_measurement`` chosen at random with
    ``seed``; giving both is an error. With neither, the paper's 30, or all markers when
    there are fewer (:data:`PAPER_N_MEASUREMENT`). Asking for more than there are is an error.
    """
    if markers is not None:
        if n_measurement is not None:
            raise ValueError("give either explicit measurement markers or a number of them to choose at random, "
                             "not both")
        idx = tuple(int(i) for i in markers)
        bad = [i for i in idx if not 0 <= i < n_markers]
        if bad:
            raise ValueError(f"measurement markers {bad} do not exist (markers are 0..{n_markers - 1})")
        if not idx:
            raise ValueError("the list of measurement markers is empty")
        if len(set(idx)) != len(idx):
            raise ValueError(f"measurement markers repeat: {list(idx)}")
        return idx
    if n_measurement is None:
        n_measurement = min(PAPER_N_MEASUREMENT, n_markers)
    if isinstance(n_measurement, bool) or int(n_measurement) != n_measurement or n_measurement < 1:
        raise ValueError(f"the number of measurement points must be a whole number >= 1, got {n_measurement!r}")
    if n_measurement > n_markers:
        raise ValueError(f"{n_measurement} measurement points asked for, but the data has only {n_markers} markers")
    return choose_measurement_markers(n_markers, int(n_measurement), seed)
