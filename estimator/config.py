"""The estimator's configuration: one frozen dataclass, validated on construction.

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

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .model import EXCITATION_SHAPES

__all__ = ["MembraneConfig", "METHODS", "PRESETS", "PAPER_N_MEASUREMENT", "preset", "choose_measurement_markers"]

METHODS = ("setpoint", "augmented")


def _as_tuple(values, name: str) -> tuple[float, ...]:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D sequence, got shape {arr.shape}")
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class MembraneConfig:
    """Everything that defines an estimator (the paper's ``init(M, N, N_CP, ...)``).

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
        disables gating.
    """

    marker_r_mm: tuple[float, ...]
    marker_phi: tuple[float, ...]
    measurement: tuple[int, ...] | None = None
    collocation_r_mm: tuple[float, ...] | None = None
    collocation_phi: tuple[float, ...] | None = None
    radius_mm: float = 60.0
    M: int = 3
    N: int = 3
    mu: float = 950.0
    d: float = 0.1
    rho: float = 0.08
    omega: float = 2 * math.pi * 0.653
    n_te: int = 1
    n_tp: int = 5
    excitation: str = "uniform"
    sigma_w: float = 0.5
    sigma_v_mm: float = 0.3
    sigma_theta: float = 0.5
    method: str = "augmented"
    window_s: float | None = None
    setpoint_warmup_periods: float = 1.0
    initial_std_mm: float = 20.0
    gate_probability: float | None = None

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        set_("marker_r_mm", _as_tuple(self.marker_r_mm, "marker_r_mm"))
        set_("marker_phi", _as_tuple(self.marker_phi, "marker_phi"))
        n = len(self.marker_r_mm)
        if n == 0:
            raise ValueError("marker_r_mm: at least one marker is needed")
        if len(self.marker_phi) != n:
            raise ValueError(f"marker_phi has {len(self.marker_phi)} entries, marker_r_mm has {n}")
        for name in ("radius_mm", "mu", "rho", "omega", "initial_std_mm"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        for name in ("d", "sigma_w", "sigma_v_mm", "sigma_theta"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.sigma_v_mm == 0:
            raise ValueError("sigma_v_mm must be > 0 (a zero measurement noise makes S singular)")
        for name, low in (("M", 1), ("N", 0), ("n_te", 1), ("n_tp", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")
            set_(name, int(v))
        if self.excitation not in EXCITATION_SHAPES:
            raise ValueError(f"excitation must be one of {EXCITATION_SHAPES}, got {self.excitation!r}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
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
        if self.window_s is not None:
            period = 2 * math.pi / self.omega
            if not (math.isfinite(self.window_s) and self.window_s >= period * (1 - 1e-9)):
                raise ValueError(
                    f"window_s={self.window_s!r} must be at least one period 2 pi / omega = {period:.4g} s"
                )
        if not (math.isfinite(self.setpoint_warmup_periods) and self.setpoint_warmup_periods >= 0):
            raise ValueError(f"setpoint_warmup_periods must be >= 0, got {self.setpoint_warmup_periods!r}")
        if self.gate_probability is not None and not (0 < self.gate_probability < 1):
            raise ValueError(f"gate_probability must be in (0, 1) or None, got {self.gate_probability!r}")

    # derived quantities ---------------------------------------------------------------
    @property
    def n_markers(self) -> int:
        return len(self.marker_r_mm)

    @property
    def n_ef(self) -> int:
        """Number of eigenfunctions ``N_EF = M (2N + 1)``."""
        return self.M * (2 * self.N + 1)

    @property
    def n_cp(self) -> int:
        """Number of collocation points ``N_CP``."""
        return len(self.collocation_r_mm) if self.collocation_r_mm is not None else len(self.measurement)

    @property
    def setpoint_window_s(self) -> float:
        return self.window_s if self.window_s is not None else 2 * (2 * math.pi / self.omega)

    def collocation_points(self) -> tuple[np.ndarray, np.ndarray]:
        """``(r, phi)`` of the collocation points, each of shape (N_CP,)."""
        if self.collocation_r_mm is not None:
            return np.asarray(self.collocation_r_mm), np.asarray(self.collocation_phi)
        idx = list(self.measurement)
        return np.asarray(self.marker_r_mm)[idx], np.asarray(self.marker_phi)[idx]

    def replace(self, **changes) -> "MembraneConfig":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


#: Model parameters of the named presets (markers come from the data).
PRESETS: dict[str, dict] = {
    "paper": dict(
        radius_mm=60.0, M=3, N=3, mu=950.0, d=0.1, rho=0.08, omega=2 * math.pi * 0.653,
        n_te=1, n_tp=5, excitation="uniform",
    ),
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
