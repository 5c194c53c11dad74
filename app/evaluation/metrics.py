"""The metrics of ``membrane evaluate`` (and of the app's panel): errors by method and horizon.

For a results file (and, when known, the truth) :func:`evaluate` computes, per method and
prediction horizon, the mean, maximum and RMS error at the held-out markers (the paper's
non-collocation points) and at the measurement markers, and the average number of
measurements available per frame (the paper: 15 of 30). The estimator is re-run over the
same measured deflections with both excitation methods, and the per-point baselines of
:mod:`app.evaluation.baselines` run on the same data; per-point methods have no data at
held-out markers, which the table says (that is the paper's point).

Errors are taken against the true deflection where a truth file exists (the truth's marker
positions expressed in the run's membrane frame), else against the measured deflection.
Frames before ``skip_s`` (the filter's start-up) are not scored (:func:`scored_frames`).
The error statistics are :func:`error_stats`, the one place they are computed.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, fields

import numpy as np
from scipy.stats import chi2

from common.units import hz_to_rad_s
from estimator import ModelParams, dominant_omega, run_filter
from estimator.points.model import is_point_params
from formats import Results

from ..pipeline import make_config
from ..pipeline.plan import DEFAULT_SKIP_S, SCORED_HORIZONS_S, scored_horizons_s
from .baselines import BASELINE_NAMES, baseline_predictions
from .positions import position_scores, reference_positions
from .stats import Coverage, ErrorStats, coverage, error_stats, interval_coverage, marker_truth

__all__ = ["ErrorStats", "HorizonScores", "Evaluation", "Coverage", "Consistency", "error_stats", "coverage",
           "consistency", "scored_frames", "reference_deflection", "marker_truth", "method_predictions", "evaluate", "DEFAULT_HORIZONS",
           "DEFAULT_SKIP_S", "ESTIMATOR_METHODS"]

DEFAULT_HORIZONS = SCORED_HORIZONS_S  # and one frame period first (app.pipeline.scored_horizons_s)
#: The fewest frames an evaluation is made of.
MIN_FRAMES = 10
ESTIMATOR_METHODS = ("augmented", "setpoint")


@dataclass(frozen=True, eq=False)
class Consistency:
    """The filter's consistency over time.

    Attributes
    ----------
    nis : ndarray of shape (F,)
        Normalised innovation squared of each update divided by its degrees of freedom (the
        measurements used): 1 on average for a consistent filter (NaN where none was used).
    nis_band : ndarray of shape (F, 2)
        The central 95 % interval of ``chi2(m) / m`` for each frame's m.
    nees : ndarray of shape (F,)
        Normalised estimation error squared of the one-frame-ahead prediction at the held-out
        markers, per marker (``mean e^2 / sigma^2``; marginal variances): 1 on average when
        its standard deviations are right.
    """

    nis: np.ndarray
    nis_band: np.ndarray
    nees: np.ndarray

    def summary(self, rows: np.ndarray) -> dict:
        nis, band, nees = self.nis[rows], self.nis_band[rows], self.nees[rows]
        ok = np.isfinite(nis)
        okn = np.isfinite(nees)
        return {"mean_nis_per_dof": float(nis[ok].mean()) if ok.any() else None,
                "nis_within_95": float(np.mean((nis[ok] >= band[ok, 0]) & (nis[ok] <= band[ok, 1]))) if ok.any()
                else None,
                "mean_nees_per_marker": float(nees[okn].mean()) if okn.any() else None}


def consistency(results: Results, ref: np.ndarray, *, extra_variance: float = 0.0) -> Consistency:
    """NIS (from the results' ``nis`` and ``used``) and NEES at the held-out markers over time."""
    F = results.t.size
    meas, held = results.is_measurement, ~results.is_measurement
    if results.nis is not None and results.used is not None:
        m = results.used[:, meas].sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            nis = np.where(m > 0, results.nis / np.maximum(m, 1), np.nan)
        band = np.column_stack([chi2.ppf(0.025, np.maximum(m, 1)), chi2.ppf(0.975, np.maximum(m, 1))]) / \
            np.maximum(m, 1)[:, None]
    else:
        nis, band = np.full(F, np.nan), np.full((F, 2), np.nan)
    e2 = (results.prior_mm - ref)[:, held] ** 2
    v = results.prior_std_mm[:, held] ** 2 + extra_variance
    with np.errstate(invalid="ignore", divide="ignore"):
        r = e2 / v
    ok = np.isfinite(r)
    n_ok = ok.sum(axis=1)
    nees = np.where(n_ok > 0, np.where(ok, r, 0.0).sum(axis=1) / np.maximum(n_ok, 1), np.nan)
    return Consistency(nis=nis, nis_band=band, nees=nees)


def scored_frames(t: np.ndarray, skip_s: float = DEFAULT_SKIP_S) -> np.ndarray:
    """(F,) bool: the frames scored, those at least ``skip_s`` after the first."""
    if not (np.isfinite(skip_s) and skip_s >= 0):
        raise ValueError(f"the start-up to skip must be a finite number of seconds >= 0, got {skip_s!r}")
    rows = t >= t[0] + skip_s
    if not rows.any():
        raise ValueError(f"the recording ({t[-1] - t[0]:.3g} s) is shorter than the {skip_s:g} s start-up that is "
                         f"not scored (--skip)")
    return rows


def reference_deflection(results: Results, truth=None, *, tol_mm: float = 3.0) -> tuple[np.ndarray, str]:
    """The deflection to score against, (F, n_markers), and its name ('truth' or 'measured')."""
    if truth is None:
        return results.measured_mm, "measured"
    if truth.t.shape != results.t.shape or not np.allclose(truth.t, results.t):
        raise ValueError("the truth's frame times differ from the results' (is it the same recording?)")
    return marker_truth(results.frame, results.marker_xy_mm, truth, tol_mm=tol_mm,
                        points_of_interest=results.extra.get("is_point_of_interest"))[2], "truth"


def _model_of(results: Results) -> ModelParams | None:
    """The run's model parameters from its results file (older files: the whole config)."""
    params = results.params()
    if params is None:
        return None
    if is_point_params(params):          # the point model: scored on what its results file holds
        return None
    known = {f.name for f in fields(ModelParams)}
    return ModelParams.from_mapping({k: v for k, v in params.items() if k in known}, source="results params_json")


def method_predictions(results: Results, horizons, *, methods=ESTIMATOR_METHODS, baselines: bool = True,
                       fourier_window_periods: float = 2.0, ar_window: int = 150) -> dict[str, np.ndarray]:
    """Predictions (H, F, n_markers) of every method at the given horizons, from the results' data."""
    out: dict[str, np.ndarray] = {}
    model = _model_of(results)
    meas = np.flatnonzero(results.is_measurement)
    if model is not None:
        for method in methods:
            variant = model.replace(method=method) if method != "setpoint" else _setpoint_variant(model, results)
            cfg = make_config(results.marker_xy_mm, results.frame, meas, variant)
            out[f"estimator ({method})"] = run_filter(cfg, results.t, results.measured_mm, horizons_s=horizons).ahead_mm
    else:  # a foreign results file: only what it holds, at its own horizons
        hs = list(results.horizons_s)
        arr = np.full((len(horizons), *results.prior_mm.shape), np.nan)
        for i, h in enumerate(horizons):
            if h in hs:
                arr[i] = results.ahead_mm[hs.index(h)]
        out["results file"] = arr
    if baselines:
        omega = model.omega if model is not None else dominant_omega(results.t, results.measured_mm)
        only_meas = np.where(results.is_measurement[None, :], results.measured_mm, np.nan)
        out.update(baseline_predictions(results.t, only_meas, horizons, omega=omega,
                                        fourier_window_periods=fourier_window_periods, ar_window=ar_window))
    return out


def _setpoint_variant(model: ModelParams, results: Results) -> ModelParams:
    """The paper's setpoint method beside a run: one series at a fixed frequency, the run's
    median cardiac fundamental when it tracked or found one (the setpoint fit has no tracking)."""
    omega = model.omega
    if results.omega_hz is not None and np.isfinite(results.omega_hz[:, 0]).any():
        omega = hz_to_rad_s(float(np.nanmedian(results.omega_hz[:, 0])))
    return model.with_method("setpoint", omega=omega)


@dataclass(frozen=True)
class HorizonScores:
    """Errors of one method at one horizon: at the held-out markers (None for a per-point
    method, which has nothing there) and at the measurement markers."""

    held_out: ErrorStats | None
    measurement: ErrorStats


@dataclass(frozen=True, eq=False)
class Evaluation:
    """All metrics of a run.

    Attributes
    ----------
    reference : {'truth', 'measured'}
        What the errors are taken against.
    frames, frames_scored : int
    skip_s : float
        The start-up not scored, s.
    markers, held_out, measurement : int
        Marker counts.
    available_per_frame : float
        Measurements that entered the filter per scored frame, on average (the paper: 15 of 30).
    horizons_s : tuple of float
    paper_table : dict of str to ErrorStats
        The paper's numbers (Section V) for this run: ``prior_held_out`` (one frame ahead at
        the non-collocation points), ``prior_measurement``, ``posterior_held_out``.
    methods : dict of str to list of HorizonScores
        Per method, one entry per horizon.
    reconstruction : dict of str to ErrorStats
        The deflection now (horizon 0) at the held-out and measurement markers: ``filtered``
        (the posterior) and, when the run was smoothed, ``smoothed`` (RTS, all frames).
    intervals : dict of str to Coverage
        The coverage of the calibrated intervals (the spec's ``*_q68_mm``, ``*_q95_mm``) at the
        held-out markers, where the results have them: ``within_1sigma`` is within ``q68``,
        ``within_2sigma`` within ``q95``.
    calibration : dict of str to Coverage
        Coverage of the one-frame-ahead prediction's standard deviation (``prior``) and of the
        smoothed one, at held-out and measurement markers.
    consistency : Consistency
        NIS and NEES over time.
    per_marker_mean_error : ndarray of shape (n_markers,)
        Mean error one frame ahead of each marker.
    point : int
        The marker shown in the deflection figure.
    predictions : dict of str to ndarray of shape (H, F, n_markers)
    reference_mm : ndarray of shape (F, n_markers)
    rows : ndarray of bool, shape (F,)
        The frames scored.
    """

    reference: str
    frames: int
    frames_scored: int
    skip_s: float
    markers: int
    held_out: int
    measurement: int
    available_per_frame: float
    horizons_s: tuple[float, ...]
    paper_table: dict[str, ErrorStats]
    methods: dict[str, list[HorizonScores]]
    reconstruction: dict[str, ErrorStats]
    calibration: dict[str, Coverage]
    consistency: Consistency = field(repr=False)
    per_marker_mean_error: np.ndarray
    point: int
    predictions: dict[str, np.ndarray] = field(repr=False)
    reference_mm: np.ndarray = field(repr=False)
    rows: np.ndarray = field(repr=False)
    positions: dict = field(default_factory=dict)
    position_reference: str | None = None
    frames_locked: int | None = None
    intervals: dict = field(default_factory=dict)

    def scores(self, method: str, horizon_s: float) -> HorizonScores:
        """The scores of ``method`` at the horizon nearest ``horizon_s``."""
        h = int(np.argmin(np.abs(np.asarray(self.horizons_s) - horizon_s)))
        return self.methods[method][h]

    def to_json(self) -> dict:
        """What ``metrics.json`` holds (horizons keyed as ``'%.4f'`` seconds)."""
        def h_key(h):
            return f"{h:.4f}"

        methods = {name: {h_key(h): {"held_out": None if s.held_out is None else s.held_out.to_dict(),
                                     "measurement": s.measurement.to_dict()}
                          for h, s in zip(self.horizons_s, per_h)}
                   for name, per_h in self.methods.items()}
        return {
            "reference": self.reference, "frames": self.frames, "frames_scored": self.frames_scored,
            "skip_s": self.skip_s, "markers": self.markers, "held_out": self.held_out,
            "measurement": self.measurement, "available_per_frame": self.available_per_frame,
            "horizons_s": list(self.horizons_s), "paper_table": {k: v.to_dict() for k, v in self.paper_table.items()},
            "methods": methods, "reconstruction": {k: v.to_dict() for k, v in self.reconstruction.items()},
            "calibration": {k: v.to_dict() for k, v in self.calibration.items()},
            "intervals": {k: {"within_q68": v.within_1sigma, "within_q95": v.within_2sigma, "n": v.n}
                          for k, v in self.intervals.items()},
            "consistency": self.consistency.summary(self.rows),
            "per_marker_mean_error": [None if not np.isfinite(v) else float(v)
                                                          for v in self.per_marker_mean_error],
            "point": self.point,
            "positions": {name: {k: v.to_dict() for k, v in d.items()} for name, d in self.positions.items()},
            "position_reference": self.position_reference, "frames_locked": self.frames_locked,
        }


def _default_point(results: Results) -> int:
    """A held-out marker near 0.7 of the radius (the paper's Fig. 5 shows p = (0.63, 0.38))."""
    held = ~results.is_measurement
    cand = np.flatnonzero(held) if held.any() else np.arange(held.size)
    r = np.hypot(*results.marker_xy_mm[cand].T)
    return int(cand[np.argmin(np.abs(r - 0.7 * results.frame.radius_mm))])


def _interval_coverage(results, ref, pos_ref, held_i, rows) -> dict:
    """The coverage of the calibrated intervals (the spec's ``*_q68_mm`` / ``*_q95_mm``, where the
    results have them) at the held-out markers: deflections against ``ref``, 3-D balls against
    ``pos_ref``."""
    x = results.extra
    out = {}
    if "prior_q68_mm" in x:
        out["prior_held_out"] = interval_coverage(results.prior_mm, x["prior_q68_mm"], x["prior_q95_mm"], ref, held_i,
                                                  rows)
    for h, lead in enumerate(np.asarray(results.horizons_s, float).reshape(-1)):
        if "ahead_q68_mm" in x:
            out[f"ahead_{lead:g}_s_held_out"] = interval_coverage(results.ahead_mm[h], x["ahead_q68_mm"][h],
                                                                  x["ahead_q95_mm"][h], ref, held_i, rows)
    if pos_ref is not None and "position_prior_q68_mm" in x and results.position_prior_mm is not None:
        out["3-D prior_held_out"] = interval_coverage(results.position_prior_mm, x["position_prior_q68_mm"],
                                                      x["position_prior_q95_mm"], pos_ref, held_i, rows)
        if "position_ahead_q68_mm" in x:
            for h, lead in enumerate(np.asarray(results.horizons_s, float).reshape(-1)):
                out[f"3-D ahead_{lead:g}_s_held_out"] = interval_coverage(
                    results.position_ahead_mm[h], x["position_ahead_q68_mm"][h], x["position_ahead_q95_mm"][h],
                    pos_ref, held_i, rows)
    return out


def evaluate(results: Results, truth=None, *, horizons=None, skip_s: float = DEFAULT_SKIP_S, baselines: bool = True,
             methods=ESTIMATOR_METHODS, point: int | None = None, tracks_position_mm=None) -> Evaluation:
    """All metrics of a run (see the module docstring).

    ``horizons`` default: one frame period, then 0.05 .. 0.5 s. The 3-D errors
    (:mod:`app.evaluation.positions`) are scored against the truth, else against
    ``tracks_position_mm`` (the measured positions of the tracks the run was made from).
    """
    n_markers = results.n_markers
    if results.n_frames < MIN_FRAMES:
        raise ValueError(f"the results have {results.n_frames} frames; an evaluation needs at least {MIN_FRAMES} "
                         "(its errors over time, the NIS and the figures)")
    if point is not None and not 0 <= point < n_markers:
        raise ValueError(f"--point {point}: the results have markers 0..{n_markers - 1}")
    if horizons is None:
        dt = float(np.median(np.diff(results.t))) if results.t.size > 1 else 0.0
        horizons = scored_horizons_s(dt)
    horizons = tuple(float(h) for h in horizons)
    rows = scored_frames(results.t, skip_s)
    ref, ref_name = reference_deflection(results, truth)
    preds = method_predictions(results, horizons, methods=methods, baselines=baselines)
    held, meas = ~results.is_measurement, results.is_measurement
    available = (np.isfinite(results.measured_mm[:, meas]).sum(axis=1) if results.used is None
                 else results.used[:, meas].sum(axis=1))
    table = {name: [HorizonScores(None if name in BASELINE_NAMES else error_stats(pred[h], ref, held, rows),
                                  error_stats(pred[h], ref, meas, rows)) for h in range(len(horizons))]
             for name, pred in preds.items()}
    paper = {"prior_held_out": error_stats(results.prior_mm, ref, held, rows),
             "prior_measurement": error_stats(results.prior_mm, ref, meas, rows),
             "posterior_held_out": error_stats(results.posterior_mm, ref, held, rows)}
    recon = {"filtered_held_out": paper["posterior_held_out"],
             "filtered_measurement": error_stats(results.posterior_mm, ref, meas, rows)}
    # against measurements (no truth) a standard deviation of the deflection is widened by the noise
    model = _model_of(results)
    noise = model.sigma_v_mm**2 if (ref_name == "measured" and model is not None) else 0.0
    held_i, meas_i = np.flatnonzero(held), np.flatnonzero(meas)
    calib = {"prior_held_out": coverage(results.prior_mm, results.prior_std_mm, ref, held_i, rows,
                                        extra_variance=noise),
             "prior_measurement": coverage(results.prior_mm, results.prior_std_mm, ref, meas_i, rows,
                                           extra_variance=noise)}
    if results.ahead_std_mm is not None:            # each horizon's own sigma (estimator.run.calibration.ahead_std)
        for h, lead in enumerate(np.asarray(results.horizons_s, float).reshape(-1)):
            calib[f"ahead_{lead:g}_s_held_out"] = coverage(results.ahead_mm[h], results.ahead_std_mm[h], ref, held_i,
                                                           rows, extra_variance=noise)
    if results.smoothed_mm is not None:
        recon["smoothed_held_out"] = error_stats(results.smoothed_mm, ref, held, rows)
        recon["smoothed_measurement"] = error_stats(results.smoothed_mm, ref, meas, rows)
        if results.smoothed_std_mm is not None:
            calib["smoothed_held_out"] = coverage(results.smoothed_mm, results.smoothed_std_mm, ref, held_i, rows,
                                                  extra_variance=noise)

    pos_ref, pos_name = reference_positions(results, truth, tracks_position_mm)
    positions = position_scores(results, pos_ref, rows)
    intervals = _interval_coverage(results, ref, pos_ref, held_i, rows)
    with np.errstate(invalid="ignore"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a marker never measured: NaN
            per_marker = np.nanmean(np.abs(results.prior_mm - ref)[rows], axis=0)
    return Evaluation(
        reference=ref_name, frames=int(results.t.size), frames_scored=int(rows.sum()), skip_s=float(skip_s),
        markers=int(n_markers), held_out=int(held.sum()), measurement=int(meas.sum()),
        available_per_frame=float(available[rows].mean()), horizons_s=horizons, paper_table=paper, methods=table,
        reconstruction=recon, calibration=calib, consistency=consistency(results, ref, extra_variance=noise),
        per_marker_mean_error=per_marker, point=_default_point(results) if point is None else int(point),
        predictions=preds, reference_mm=ref, rows=rows, positions=positions, position_reference=pos_name,
        frames_locked=None if results.locked is None else int((rows & results.locked).sum()), intervals=intervals,
    )
