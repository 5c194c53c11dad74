"""Results files (``results.npz``, spec version 1): what a run of the estimator writes.

The required arrays of the spec are the first fields of :class:`Results`; the spec's
optional arrays and this project's own optional arrays (documented in the README) are
typed optional fields; anything else a file holds is kept in :attr:`Results.extra`.

The horizon rule of ``ahead_mm`` ("a prediction for frame k made from data up to
``t_k - h``") is decided in one place, :func:`estimator.run.filter_run.lead_source_frames`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from .frame import MembraneFrame
from .npz import FormatError, check_times, read_npz, require, write_npz_atomic
from .tracks import FRAME_KEYS, frame_from_arrays, frame_to_arrays

__all__ = ["Results", "load_results", "save_results", "REQUIRED_SHAPES", "OPTIONAL_SHAPES"]

#: Required arrays besides ``t`` and the frame (F frames, M markers, H horizons).
REQUIRED_SHAPES = {
    "marker_xy_mm": ("M", 2), "marker_rest_mm": ("M", 3), "is_measurement": ("M",),
    "measured_mm": ("F", "M"), "prior_mm": ("F", "M"), "posterior_mm": ("F", "M"), "prior_std_mm": ("F", "M"),
    "horizons_s": ("H",), "ahead_mm": ("H", "F", "M"),
}
#: Optional arrays: the spec's, then this project's (README, "Results: optional arrays").
OPTIONAL_SHAPES = {
    "smoothed_mm": ("F", "M"), "smoothed_std_mm": ("F", "M"), "omega_hz": ("F", "E"), "omega_std_hz": ("F", "E"),
    "log_likelihood": ("F",), "nis": ("F",), "rejected": ("F", "M"),
    "posterior_std_mm": ("F", "M"), "used": ("F", "M"), "tracking_rejected": ("F", "M"), "health": ("F",),
    "frame_offset_mm": ("F", 3), "prior_std_scale": ("F",), "ahead_std_mm": ("H", "F", "M"),
    # the spec's "3-D positions" (optional, version 1)
    "position_prior_mm": ("F", "M", 3), "position_posterior_mm": ("F", "M", 3),
    "position_ahead_mm": ("H", "F", "M", 3), "position_prior_cov_mm2": ("F", "M", 3, 3), "locked": ("F",),
    "mu_identified": ("K", 4),
}
_BOOL = {"is_measurement", "rejected", "used", "tracking_rejected", "locked"}


@dataclass(eq=False)
class Results:
    """What a run of the estimator writes; arrays as in the spec (F frames, M markers, H horizons).

    Attributes
    ----------
    t : ndarray of shape (F,)
    frame : MembraneFrame
    marker_xy_mm : ndarray of shape (M, 2)
    marker_rest_mm : ndarray of shape (M, 3)
    is_measurement : ndarray of bool, shape (M,)
    measured_mm, prior_mm, posterior_mm, prior_std_mm : ndarray of shape (F, M)
    horizons_s : ndarray of shape (H,)
    ahead_mm : ndarray of shape (H, F, M)
    smoothed_mm, smoothed_std_mm : ndarray of shape (F, M), optional
        RTS-smoothed deflection and its standard deviation (spec, optional).
    omega_hz, omega_std_hz : ndarray of shape (F, E), optional
        Excitation fundamentals in use and their standard deviations (spec, optional).
    log_likelihood, nis : ndarray of shape (F,), optional
        Per-frame innovation log-likelihood and normalised innovation squared (spec, optional).
    rejected : ndarray of bool, shape (F, M), optional
        Measurements rejected by the gate or the health monitor (spec, optional).
    params_json : str, optional
        The model parameters of the run as JSON (spec, optional; what ``--params`` reads).
    posterior_std_mm : ndarray of shape (F, M), optional
        Standard deviation of ``posterior_mm`` (this project).
    used : ndarray of bool, shape (F, M), optional
        Measurements that entered the filter (this project).
    tracking_rejected : ndarray of bool, shape (F, M), optional
        Image measurements refused by the tracker's gates (this project, recordings only).
    health : ndarray of int, shape (F,), optional
        The health monitor's state per frame: 0 ok, 1 warned, 2 reset (this project).
    frame_offset_mm : ndarray of shape (F, 3), optional
        The residual-frame states (offset along the normal, two tilts as mm at the rim) (this project).
    prior_std_scale : ndarray of shape (F,), optional
        The factor ``prior_std_mm`` carries: the model's prior standard deviation times it is the
        one reported (:func:`estimator.run.calibration.innovation_scale`) (this project).
    ahead_std_mm : ndarray of shape (H, F, M), optional
        The standard deviation of each ``ahead_mm`` along the normal, the fallback's included
        (:func:`estimator.run.calibration.ahead_std`); NaN where the run has not yet scored enough of
        its own predictions at that lead (this project).
    position_prior_mm, position_posterior_mm : ndarray of shape (F, M, 3), optional
        Predicted and estimated 3-D positions in the world frame (spec, "3-D positions").
    position_ahead_mm : ndarray of shape (H, F, M, 3), optional
        3-D prediction for frame k from data up to ``t_k - horizons_s[h]`` (spec).
    position_prior_cov_mm2 : ndarray of shape (F, M, 3, 3), optional
        Covariance of ``position_prior_mm`` (spec).
    locked : ndarray of bool, shape (F,), optional
        False where the estimator has no usable prediction yet (spec).
    mu_identified : ndarray of shape (K, 4), optional
        This project's: each identification of ``mu`` at an acquisition: time (s), the model's
        ``mu``, the ``mu`` found (NaN: not identified), 1 where the model switched to it (the run's
        model from then on; ``params_json`` is the model the run started with).
    extra : dict of str to ndarray
        Any other array of a file that was read (kept, written back).
    """

    t: np.ndarray
    frame: MembraneFrame
    marker_xy_mm: np.ndarray
    marker_rest_mm: np.ndarray
    is_measurement: np.ndarray
    measured_mm: np.ndarray
    prior_mm: np.ndarray
    posterior_mm: np.ndarray
    prior_std_mm: np.ndarray
    horizons_s: np.ndarray
    ahead_mm: np.ndarray
    smoothed_mm: np.ndarray | None = None
    smoothed_std_mm: np.ndarray | None = None
    omega_hz: np.ndarray | None = None
    omega_std_hz: np.ndarray | None = None
    log_likelihood: np.ndarray | None = None
    nis: np.ndarray | None = None
    rejected: np.ndarray | None = None
    params_json: str | None = None
    posterior_std_mm: np.ndarray | None = None
    used: np.ndarray | None = None
    tracking_rejected: np.ndarray | None = None
    health: np.ndarray | None = None
    frame_offset_mm: np.ndarray | None = None
    prior_std_scale: np.ndarray | None = None
    ahead_std_mm: np.ndarray | None = None
    position_prior_mm: np.ndarray | None = None
    position_posterior_mm: np.ndarray | None = None
    position_ahead_mm: np.ndarray | None = None
    position_prior_cov_mm2: np.ndarray | None = None
    locked: np.ndarray | None = None
    mu_identified: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return self.t.size

    @property
    def n_markers(self) -> int:
        return self.marker_xy_mm.shape[0]

    def params(self) -> dict | None:
        """The run's model parameters (``params_json``, or an older file's ``config_json``), or None."""
        text = self.params_json
        if text is None and "config_json" in self.extra:
            text = str(self.extra["config_json"])
        if text is None:
            return None
        try:
            out = json.loads(text)
        except json.JSONDecodeError as e:
            raise FormatError(f"results: params_json is not valid JSON ({e})") from None
        if not isinstance(out, dict):
            raise FormatError("results: params_json must hold a JSON object")
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array to write, by its name in the file."""
        out = {**self.extra, "t": self.t, **frame_to_arrays(self.frame)}
        for k in REQUIRED_SHAPES:
            out[k] = np.asarray(getattr(self, k))
        for k in OPTIONAL_SHAPES:
            v = getattr(self, k)
            if v is not None:
                out[k] = np.asarray(v)
        for k in _BOOL:
            if k in out:
                out[k] = out[k].astype(bool)
        if self.params_json is not None:
            out["params_json"] = np.array(self.params_json)
        return out


def _check_shapes(path, arrays: dict) -> None:
    dims = {"F": np.asarray(arrays["t"]).size}
    for spec in (REQUIRED_SHAPES, OPTIONAL_SHAPES):
        for k, shape in spec.items():
            if k not in arrays:
                continue
            a = np.asarray(arrays[k])
            if a.ndim != len(shape):
                raise FormatError(f"{path}: '{k}' has shape {a.shape}, expected {shape}")
            for n, s in zip(a.shape, shape):
                if isinstance(s, int) and n != s or isinstance(s, str) and dims.setdefault(s, n) != n:
                    raise FormatError(f"{path}: '{k}' has shape {a.shape}, inconsistent with {shape} "
                                      f"(F, M, H = {dims})")


def save_results(path, results: Results) -> None:
    """Write a results file atomically (checked as the reader checks it)."""
    arrays = results.arrays()
    check_times(path, np.asarray(arrays["t"]))
    _check_shapes(path, arrays)
    write_npz_atomic(path, arrays)


def load_results(path) -> Results:
    """Read and check a results file; a :class:`FormatError` names the file and what is wrong."""
    data = read_npz(path)
    if "prior_mm" not in data and "position_mm" in data:
        raise FormatError(f"{path}: a tracks file (it has 'position_mm'), not a results file ('prior_mm')")
    t = check_times(path, require(path, data, "t", 1))
    frame = frame_from_arrays(path, data)
    if frame is None:
        raise FormatError(f"{path}: required membrane frame arrays {list(FRAME_KEYS)} missing")
    for k, shape in REQUIRED_SHAPES.items():
        require(path, data, k, len(shape), "fiub")
    for k in _BOOL:
        if k in data and data[k].dtype != bool:
            raise FormatError(f"{path}: '{k}' must be bool, got {data[k].dtype}")
    _check_shapes(path, data)
    optional = {k: data[k] for k in OPTIONAL_SHAPES if k in data}
    params = str(data["params_json"]) if "params_json" in data else None
    known = {"t", *FRAME_KEYS, *REQUIRED_SHAPES, *OPTIONAL_SHAPES, "params_json"}
    return Results(t=t, frame=frame, **{k: data[k] for k in REQUIRED_SHAPES}, **optional, params_json=params,
                   extra={k: v for k, v in data.items() if k not in known})
