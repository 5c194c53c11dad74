"""3-D motion of tracked points where no rim is known (real hearts): the point model.

The membrane model (:mod:`estimator.model.modes`) predicts the deflection along the normal of a
rim plane. Points on a real heart have no rim, and they move sideways as much as along any
normal. The point model predicts whole 3-D positions. Its state has a few spatial
*components* ``theta_c`` (a data-driven basis: principal components of the measured
coordinates over a training span, :func:`estimator.points.fit.fit_points`), and each
component has the structure of the membrane's excitation plus a coloured model error::

    y_k = m + B theta_k + v_k,          v_k ~ N(0, sigma_v^2 I)         (stacked x, y, z of the measured points)
    theta_k^c = (sum of oscillators) + level + e_k^c
    oscillator pair (a, b) of frequency f:  rotated by 2 pi f dt per step, drift sigma_theta^2 dt
    level:                                   random walk, sigma_level^2 dt
    e_k^c = sum_i phi_ci e_{k-i}^c + eta,    eta ~ N(0, sigma_ar_c^2)   (AR(p) residual, companion form)

The oscillators are the Fourier series of the excitation (Eq. (13)'s harmonics of the cardiac
fundamental, a respiratory series and the sidebands ``k f_c +- j f_r`` of breathing's
multiplicative modulation of the heartbeat), estimated in the state as the ``augmented``
method does. The model contains the per-point statistics it is compared with: with a full
basis (``B`` square and orthonormal) each coordinate of each point is its own filter; with
no oscillators it is an AR(p) predictor per component; with ``sigma_theta -> 0`` and the
coefficients estimated from the training span it is a fixed Fourier series.

The columns of ``B`` on the measured rows are orthonormal, so when every measured
coordinate of a frame is present, ``z = B^T (y - m)`` is a sufficient statistic with white
noise ``sigma_v^2 I``: the filter is then one small filter per component
(:func:`estimator.points.run.run_points`, vectorised over the components). A frame where only some measured points
are seen couples the components; such a run uses the joint filter (dense, slower).
Points that are not measured are read out through their rows of ``B`` (a regression on the
components over the training span).

The AR block steps once per frame, so frame times must be uniform (the model's ``dt_s``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_discrete_lyapunov

from estimator.points.direct import DirectPredictor

__all__ = ["PointModel", "initial_state", "oscillator_frequencies", "oscillator_orders", "component_blocks",
           "is_point_params"]

#: The ``kind`` a point model's parameters carry in a parameters file.
POINT_KIND = "points"


def oscillator_frequencies(f_cardiac_hz: float, n_tp: int, f_resp_hz: float | None = None, n_tr: int = 0,
                           n_sb: int = 0) -> np.ndarray:
    """The oscillator frequencies, Hz: cardiac harmonics ``k f_c`` (k = 1..n_tp), respiratory
    harmonics ``j f_r`` (j = 1..n_tr), then the sidebands ``k f_c +- j f_r`` (j = 1..n_sb) of a
    heartbeat whose amplitude and baseline breathing modulates (a product of the two series)."""
    out = [k * f_cardiac_hz for k in range(1, n_tp + 1)]
    if f_resp_hz is not None:
        out += [j * f_resp_hz for j in range(1, n_tr + 1)]
        out += [k * f_cardiac_hz + s * j * f_resp_hz for k in range(1, n_tp + 1) for j in range(1, n_sb + 1)
                for s in (-1, 1)]
    return np.asarray(out, dtype=np.float64)


def oscillator_orders(n_tp: int, n_tr: int = 0, n_sb: int = 0, respiratory: bool = False) -> np.ndarray:
    """(n_osc, 2): each oscillator's frequency as ``a f_c + b f_r`` (the order of
    :func:`oscillator_frequencies`), so that a tracked cardiac fundamental moves each by ``a``."""
    out = [(k, 0) for k in range(1, n_tp + 1)]
    if respiratory:
        out += [(0, j) for j in range(1, n_tr + 1)]
        out += [(k, s * j) for k in range(1, n_tp + 1) for j in range(1, n_sb + 1) for s in (-1, 1)]
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


@dataclass(frozen=True, eq=False)
class PointModel:
    """The point model's parameters (all identified from a training span; see the module).

    Attributes
    ----------
    dt_s : float
        Frame step, s (the AR block steps once per frame).
    t0_s : float
        Time of ``state0``.
    f_cardiac_hz, f_resp_hz : float, float or None
        Fundamentals, Hz (fixed).
    n_tp, n_tr, n_sb : int
        Cardiac harmonics, respiratory harmonics, sideband orders (:func:`oscillator_frequencies`).
    measurement : tuple of int
        Markers whose coordinates are measured.
    mean_mm : ndarray of shape (3 M,)
        Mean position of every marker's coordinates (x, y, z of marker 0, then marker 1, ...).
    basis : ndarray of shape (3 M, K)
        ``B``: orthonormal columns on the measured rows; the other rows a regression on the components.
    residual_var_mm2 : ndarray of shape (3 M,)
        Variance of each coordinate that the components leave unexplained (training span).
    ar : ndarray of shape (K, p)
        AR coefficients of each component's residual (zero-padded).
    sigma_ar_mm : ndarray of shape (K,)
        Their innovation standard deviations.
    state0 : ndarray of shape (K, 2 n_osc + 1)
        Oscillator pairs and level of each component at ``t0_s``.
    sigma_theta, sigma_level : float
        Drift of the oscillator coefficients and of the level, mm per sqrt(s).
    sigma_v_mm : float
        Measurement noise, mm.
    track_phase : bool
        The cardiac fundamental of the oscillators follows the run (each frame the cardiac period
        of the measured trajectory so far, :func:`estimator.points.direct.causal_period`, within
        :data:`estimator.points.run.PHASE_TRACK_BAND` of ``f_cardiac_hz``): a heart whose rate drifts keeps its phase.
    direct : DirectPredictor or None
        The direct predictions at each lead that the predictions ahead (and the position now of
        markers not measured) are (:mod:`estimator.points.direct`); None: the filter's own.
    info : dict
        How the model was chosen (orders, criteria, objective): reported, not used.
    """

    dt_s: float
    t0_s: float
    f_cardiac_hz: float
    f_resp_hz: float | None
    n_tp: int
    n_tr: int
    n_sb: int
    measurement: tuple
    mean_mm: np.ndarray
    basis: np.ndarray
    residual_var_mm2: np.ndarray
    ar: np.ndarray
    sigma_ar_mm: np.ndarray
    state0: np.ndarray
    sigma_theta: float
    sigma_level: float
    sigma_v_mm: float
    track_phase: bool = False
    direct: DirectPredictor | None = None
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        for name in ("mean_mm", "basis", "residual_var_mm2", "ar", "sigma_ar_mm", "state0"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        object.__setattr__(self, "measurement", tuple(int(m) for m in self.measurement))
        S, K = self.basis.shape if self.basis.ndim == 2 else (None, None)
        checks = [
            (self.basis.ndim == 2 and S % 3 == 0 and K >= 1, f"basis must be (3 M, K), got {self.basis.shape}"),
            (self.mean_mm.shape == (S,), f"mean_mm must have shape ({S},), got {self.mean_mm.shape}"),
            (self.residual_var_mm2.shape == (S,), "residual_var_mm2 must have one value per coordinate"),
            (self.ar.ndim == 2 and self.ar.shape[0] == K, f"ar must be (K = {K}, p), got {self.ar.shape}"),
            (self.sigma_ar_mm.shape == (K,), "sigma_ar_mm must have one value per component"),
            (self.state0.shape == (K, 2 * self.n_osc + 1),
             f"state0 must be (K, 2 n_osc + 1) = ({K}, {2 * self.n_osc + 1}), got {self.state0.shape}"),
            (np.isfinite(self.dt_s) and self.dt_s > 0, f"dt_s must be > 0, got {self.dt_s}"),
            (np.isfinite(self.f_cardiac_hz) and self.f_cardiac_hz > 0, "f_cardiac_hz must be > 0"),
            (self.f_resp_hz is None or (np.isfinite(self.f_resp_hz) and self.f_resp_hz > 0), "f_resp_hz must be > 0"),
            (min(self.n_tp, self.n_tr, self.n_sb) >= 0, "harmonic counts must be >= 0"),
            (all(0 <= m < S // 3 for m in self.measurement) and len(set(self.measurement)) == len(self.measurement)
             and self.measurement, f"measurement must be distinct markers in 0..{S // 3 - 1}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"point model: {msg}")
        for name in ("sigma_theta", "sigma_level", "sigma_v_mm"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and 0 <= v < 1e6):
                raise ValueError(f"point model: {name} must be in [0, 1e6), got {v}")
        if self.direct is not None and (self.direct.train_post_mm.shape[1] != S
                                        or set(self.direct.rows) != set(self.measured_rows().tolist())):
            raise ValueError("point model: the direct predictors are of other markers than the model's")
        if not (np.all(np.isfinite(self.basis)) and np.all(np.isfinite(self.mean_mm))
                and np.all(np.isfinite(self.ar)) and np.all(self.sigma_ar_mm >= 0)
                and np.all(self.residual_var_mm2 >= 0) and np.all(np.isfinite(self.state0))):
            raise ValueError("point model: arrays must be finite, variances >= 0")

    @property
    def n_markers(self) -> int:
        return self.basis.shape[0] // 3

    @property
    def n_components(self) -> int:
        return self.basis.shape[1]

    @property
    def p(self) -> int:
        return self.ar.shape[1]

    @property
    def frequencies_hz(self) -> np.ndarray:
        return oscillator_frequencies(self.f_cardiac_hz, self.n_tp, self.f_resp_hz, self.n_tr, self.n_sb)

    @property
    def n_osc(self) -> int:
        return int(self.frequencies_hz.size)

    @property
    def block_size(self) -> int:
        """States per component: oscillator pairs, the level, the AR companion (at least one)."""
        return 2 * self.n_osc + 1 + max(self.p, 1)

    def measured_rows(self) -> np.ndarray:
        return np.concatenate([3 * m + np.arange(3) for m in self.measurement])

    def replace(self, **changes) -> "PointModel":
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d.update(changes)
        return PointModel(**d)

    # --- parameters files
    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "direct"}
        d = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}
        d["measurement"] = list(self.measurement)
        d["direct"] = None if self.direct is None else self.direct.to_dict()
        return {"kind": POINT_KIND, **d}

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @classmethod
    def from_mapping(cls, data: dict, *, source: str = "parameters") -> "PointModel":
        if not isinstance(data, dict) or data.get("kind") != POINT_KIND:
            raise ValueError(f"{source}: not a point model (no \"kind\": \"{POINT_KIND}\")")
        names = set(cls.__dataclass_fields__)
        unknown = set(data) - names - {"kind"}
        missing = {n for n in names if n not in ("info", "direct", "track_phase")} - set(data)
        if unknown or missing:
            raise ValueError(f"{source}: point model keys: unknown {sorted(unknown)}, missing {sorted(missing)}")
        try:
            kw = {k: data[k] for k in names if k in data}
            for k in ("n_tp", "n_tr", "n_sb"):
                if not isinstance(kw[k], int) or isinstance(kw[k], bool):
                    raise ValueError(f"{k} must be an integer, got {kw[k]!r}")
            for k in ("dt_s", "t0_s", "f_cardiac_hz", "sigma_theta", "sigma_level", "sigma_v_mm"):
                kw[k] = float(kw[k])
            if kw["f_resp_hz"] is not None:
                kw["f_resp_hz"] = float(kw["f_resp_hz"])
            if not isinstance(kw.get("info", {}), dict):
                raise ValueError("info must be an object")
            if not isinstance(kw.get("track_phase", False), bool):
                raise ValueError(f"track_phase must be true or false, got {kw['track_phase']!r}")
            if kw.get("direct") is not None:
                kw["direct"] = DirectPredictor.from_mapping(kw["direct"])
            return cls(**kw)
        except (TypeError, ValueError) as e:
            msg = str(e)
            raise ValueError(f"{source}: {msg if msg.startswith('point model') else 'point model: ' + msg}") from None


def is_point_params(data) -> bool:
    """True for a parameters mapping of a point model (``"kind": "points"``)."""
    return isinstance(data, dict) and data.get("kind") == POINT_KIND


def component_blocks(model: PointModel) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-component transition ``Phi`` (K, s, s), process noise ``Q`` (K, s, s), the read-out
    ``h`` (s,) of a component's value, and the AR block's stationary covariance (K, s, s) (zero
    elsewhere) for one frame step."""
    K, s, no, p = model.n_components, model.block_size, 2 * model.n_osc, max(model.p, 1)
    dt = model.dt_s
    Phi = np.zeros((K, s, s))
    Q = np.zeros((K, s, s))
    for i, f in enumerate(model.frequencies_hz):
        a = 2 * np.pi * f * dt
        Phi[:, 2 * i:2 * i + 2, 2 * i:2 * i + 2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    idx = np.arange(no)
    Q[:, idx, idx] = model.sigma_theta ** 2 * dt
    Phi[:, no, no] = 1.0
    Q[:, no, no] = model.sigma_level ** 2 * dt
    j = no + 1
    if model.p:
        Phi[:, j, j:j + model.p] = model.ar
    if p > 1:
        Phi[:, j + 1:j + p, j:j + p - 1] = np.eye(p - 1)
    Q[:, j, j] = model.sigma_ar_mm ** 2
    h = np.zeros(s)
    h[0:no:2] = 1.0
    h[no] = 1.0
    h[j] = 1.0
    P_ar = np.zeros((K, s, s))
    for c in range(K):
        A, W = Phi[c, j:, j:], Q[c, j:, j:]
        if np.max(np.abs(np.linalg.eigvals(A))) < 0.999:
            P_ar[c, j:, j:] = solve_discrete_lyapunov(A, W)
        else:                                         # not stationary: a wide, finite start
            P_ar[c, j:, j:] = np.eye(p) * 10 * max(model.sigma_ar_mm[c], 1e-3) ** 2
    return Phi, Q, h, P_ar


def initial_state(model: PointModel, t_first: float) -> tuple[np.ndarray, np.ndarray]:
    """The filter's start at ``t_first``: ``state0`` with its oscillators rotated from ``t0_s``,
    known to the drift of a second (``sigma_theta``, ``sigma_level``; they were fitted on the
    training span), and the AR block at its stationary covariance. Returns (K, s), (K, s, s)."""
    K, s, no = model.n_components, model.block_size, 2 * model.n_osc
    x = np.zeros((K, s))
    x[:, :no + 1] = model.state0
    lag = t_first - model.t0_s
    for i, f in enumerate(model.frequencies_hz):
        a = 2 * np.pi * f * lag
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        x[:, 2 * i:2 * i + 2] = x[:, 2 * i:2 * i + 2] @ R.T
    P = component_blocks(model)[3]
    P[:, np.arange(no), np.arange(no)] = model.sigma_theta ** 2
    P[:, no, no] = model.sigma_level ** 2
    return x, P
