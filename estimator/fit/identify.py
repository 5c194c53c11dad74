"""Identification: the model's parameters from the data, by maximum likelihood.

The filter computes the innovation log-likelihood of every update; summed over a training
span it is the likelihood of the parameters given the measurements (the prediction-error
decomposition of a linear-Gaussian state-space model; Schweppe 1965, Harvey 1989, ch. 3).
:func:`fit` maximises it over the chosen free parameters:

- every free parameter is optimised as its logarithm, within bounds (a factor 10^4 either
  side of its start for material and noise, +-25 % for frequencies);
- a global stage (a scrambled Sobol design over a factor 10 either side, ``scipy.stats.qmc``),
  then a local one (``scipy.optimize.minimize``, Powell's method: derivative-free, for a
  likelihood with ridges) from the best few design points;
- approximate standard errors from a central-difference Hessian of the log-likelihood at
  the optimum (in log space, then by the delta method), AIC and BIC, and warnings where the
  data cannot tell parameters apart (from deflections alone only ``mu / rho``, ``d / rho``
  and ``sigma_w / rho`` are identifiable, so ``rho`` is fixed unless asked for).

The choice of model orders by BIC is :mod:`estimator.fit.orders`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy import optimize
from scipy.stats import qmc

from common.units import hz_to_rad_s
from estimator.fit.workers import FitWorkers, can_fork, hessian
from estimator.model.config import MembraneConfig, ModelParams
from estimator.online.frequency import find_fundamentals
from estimator.run.filter_run import run_filter

__all__ = ["FitResult", "fit", "log_likelihood", "held_out_log_score", "marker_folds", "FITTABLE", "DEFAULT_FREE",
           "default_free", "OBJECTIVES", "finite_or_none"]

#: Parameters that can be fitted (all positive: optimised as logarithms).
FITTABLE = ("mu", "d", "rho", "sigma_w", "sigma_v_mm", "sigma_theta", "omega", "omega_resp", "sigma_omega",
            "sigma_omega_rate", "radius_margin")
#: What is fitted unless ``free`` says otherwise (``omega_resp`` too when the model breathes;
#: ``sigma_omega`` too when it tracks its frequencies).
DEFAULT_FREE = ("mu", "d", "sigma_w", "sigma_v_mm", "sigma_theta", "omega")
_FREQUENCIES = ("omega", "omega_resp")


@dataclass(frozen=True)
class FitResult:
    """A maximum-likelihood fit.

    Attributes
    ----------
    params : ModelParams
        The fitted model (the other parameters as given).
    free : tuple of str
        The fitted parameters.
    values, std_errors : dict of str to float
        Each fitted value and its approximate standard error (inf where the likelihood is
        flat in that direction), in the parameter's units.
    log_likelihood : float
        At the optimum, over the training span.
    held_out_log_likelihood : float or None
        Of the frames after the training span, per scalar measurement (None without them).
    n_observations : int
        Scalar measurements in the training span.
    aic, bic : float
    correlations : ndarray of shape (k, k)
        Of the log-parameters, from the inverse Hessian.
    warnings : list of str
    n_evaluations : int
        Likelihood evaluations (each a run of the filter over the training span).
    seconds : float
    interrupted : bool
        True when the fit was stopped (Ctrl-C) and this is the best so far.
    """

    params: ModelParams
    free: tuple[str, ...]
    values: dict[str, float]
    std_errors: dict[str, float]
    log_likelihood: float
    held_out_log_likelihood: float | None
    n_observations: int
    aic: float
    bic: float
    correlations: np.ndarray
    warnings: list[str] = field(default_factory=list)
    n_evaluations: int = 0
    seconds: float = 0.0
    interrupted: bool = False
    objective: str = "innovations"
    marker_score: float | None = None

    def to_json(self) -> dict:
        """What ``--params-out`` writes (``"params"`` is what ``--params`` reads)."""
        return {
            "params": self.params.to_dict(),
            "fitted": {k: {"value": self.values[k], "std_error": finite_or_none(self.std_errors[k])} for k in self.free},
            "log_likelihood": self.log_likelihood, "held_out_log_likelihood_per_measurement":
                self.held_out_log_likelihood, "n_observations": self.n_observations, "aic": self.aic,
            "bic": self.bic, "correlations": {"order": list(self.free),
                                              "matrix": np.round(self.correlations, 4).tolist()},
            "warnings": self.warnings, "n_evaluations": self.n_evaluations, "seconds": round(self.seconds, 3),
            "interrupted": self.interrupted, "objective": self.objective,
            "held_out_marker_score_per_value": self.marker_score,
        }


def finite_or_none(v: float):
    return None if not math.isfinite(v) else v


def log_likelihood(config: MembraneConfig, t: np.ndarray, measured: np.ndarray) -> tuple[float, int]:
    """The innovation log-likelihood of the run over these frames, and the number of scalar
    measurements that entered it; ``-inf`` when the model breaks down on the data (a
    transition that cannot be computed, a covariance that is not positive definite)."""
    try:
        run = run_filter(config, t, measured, horizons_s=())
    except (ValueError, np.linalg.LinAlgError, FloatingPointError):
        return -math.inf, 0
    ll = run.total_log_likelihood
    return (ll if math.isfinite(ll) else -math.inf), int(run.used.sum())


def marker_folds(measurement, n_folds: int, need: int = 1) -> list[tuple[int, ...]]:
    """The measurement markers dealt into at least ``n_folds`` groups (interleaved in their
    order), more when needed for the markers left in to be at least ``need`` (the model's
    collocation points: N_EF)."""
    meas = tuple(measurement)
    n = len(meas)
    if n - 1 < need:
        raise ValueError(f"cross-validation over markers needs more than {need} measurement markers for this model "
                         f"(N_EF = {need}); there are {n}: lower M or N, or fit the innovations")
    k = max(2, min(int(n_folds), n))
    while n - math.ceil(n / k) < need:
        k += 1
    return [meas[i::k] for i in range(k)]


def held_out_log_score(config: MembraneConfig, t: np.ndarray, measured: np.ndarray, n_folds: int = 3
                       ) -> tuple[float, int]:
    """Cross-validation over markers: the measurement markers dealt into folds; for each fold,
    the filter runs on the other markers and the fold's measurements are scored by their
    one-frame-ahead predictive density ``N(prior, prior_std^2 + sigma_v^2)`` (marginal per
    value). Returns the summed log density and the number of values scored (``-inf`` when the
    model breaks down). It rewards what the model is for, predicting where it measures nothing,
    with honest standard deviations; the innovation likelihood rewards a model flexible enough
    to follow its measured markers' own errors."""
    total, n = 0.0, 0
    var_v = config.sigma_v_mm**2
    for fold in marker_folds(config.measurement, n_folds, config.n_ef):
        rest = tuple(m for m in config.measurement if m not in fold)
        try:
            run = run_filter(config.replace(measurement=rest), t, measured, horizons_s=(), read_out=fold)
        except (ValueError, np.linalg.LinAlgError, FloatingPointError):
            return -math.inf, 0
        cols = list(fold)
        y, mean = measured[:, cols], run.prior_mm[:, cols]
        var = run.prior_std_mm[:, cols] ** 2 + var_v
        ok = np.isfinite(y)
        if not ok.any():
            continue
        r2 = (y[ok] - mean[ok]) ** 2 / var[ok]
        total += float(-0.5 * (r2 + np.log(2 * np.pi * var[ok])).sum())
        n += int(ok.sum())
    return (total if math.isfinite(total) else -math.inf), n


#: What :func:`fit` maximises: the innovation log-likelihood of the measured markers, or the
#: cross-validated predictive density of markers left out (:func:`held_out_log_score`).
OBJECTIVES = ("innovations", "held-out-markers")


class _Objective:
    """``-log L`` (or ``-`` the held-out score) of the log-parameters, counting evaluations and
    keeping the best."""

    def __init__(self, base: ModelParams, build, free, t, measured, progress, objective="innovations", n_folds=3,
                 should_stop=None):
        self.base, self.build, self.free, self.t, self.measured = base, build, tuple(free), t, measured
        self.progress, self.should_stop = progress, should_stop
        self.objective, self.n_folds = objective, n_folds
        self.n = 0
        self.best = (math.inf, None)

    def model(self, theta: np.ndarray) -> ModelParams:
        return self.base.replace(**{name: float(np.exp(v)) for name, v in zip(self.free, theta)})

    def config(self, theta: np.ndarray) -> MembraneConfig:
        return self.build(self.model(theta))

    def __call__(self, theta: np.ndarray) -> float:
        if self.should_stop is not None and self.should_stop():
            raise KeyboardInterrupt                      # stopped from outside: the best so far is kept
        self.n += 1
        try:
            cfg = self.config(theta)
        except ValueError:
            return 1e300
        if self.objective == "innovations":
            ll, _ = log_likelihood(cfg, self.t, self.measured)
        else:
            ll, _ = held_out_log_score(cfg, self.t, self.measured, self.n_folds)
        value = -ll if math.isfinite(ll) else 1e300
        if value < self.best[0]:
            self.best = (value, np.array(theta, dtype=float))
        if self.progress is not None:
            self.progress(self.n, -self.best[0])
        return value


def _bounds(base: ModelParams, free, factor: float = 1e4) -> list[tuple[float, float]]:
    """Log-space bounds: ``factor`` either side of the start for material and noise (the
    global design uses a factor 10), +-25 % for frequencies, 1.02..10 for a radius margin."""
    out = []
    for name in free:
        v = getattr(base, name)
        if v is None or not v > 0:
            raise ValueError(f"{name} = {v!r} cannot be fitted: its start must be a positive number")
        if name == "radius_margin":                      # the rim beyond the markers, up to 10 times as far
            out.append((math.log(1.02), math.log(10.0)))
            continue
        span = math.log(1.25) if name in _FREQUENCIES else math.log(factor)
        out.append((math.log(v) - span, math.log(v) + span))
    return out


def default_free(model: ModelParams, *, rimless: bool = False) -> list[str]:
    """The parameters a fit frees when none are named: :data:`DEFAULT_FREE`, with ``omega_resp``
    when the model breathes, ``sigma_omega`` when its fundamentals are tracked, and
    ``radius_margin`` for data without a rim (a heart's: the radius is a modelling choice)."""
    free = list(DEFAULT_FREE)
    if model.respiratory:
        free.append("omega_resp")
    if model.frequency == "track":
        free.append("sigma_omega")
    if rimless:
        free.append("radius_margin")
    return free


def fit(base: ModelParams, build: Callable[[ModelParams], MembraneConfig], t: np.ndarray, measured: np.ndarray, *,
        free=None, train_until: float | None = None, n_design: int = 16, n_local: int = 2,
        max_evaluations: int = 600, seed: int = 0, objective: str = "innovations", n_folds: int = 3,
        progress: Callable[[int, float], None] | None = None,
        should_stop: Callable[[], bool] | None = None, workers: int = 1) -> FitResult:
    """Maximum-likelihood fit of ``base``'s free parameters to the measurements.

    Parameters
    ----------
    base : ModelParams
        The model; the free parameters' values are the starts.
    build : callable(ModelParams) -> MembraneConfig
        The config of a model for the data's markers (``MarkerGeometry.config``: it applies
        ``radius_margin`` to data without a rim).
    t : ndarray of shape (F,)
    measured : ndarray of shape (F, n_markers)
        Deflections, NaN where missing (held-out markers are not used by the filter).
    free : sequence of str, optional
        Default :data:`DEFAULT_FREE`, with ``omega_resp`` when the model breathes and
        ``sigma_omega`` when it tracks its frequencies.
    train_until : float, optional
        Only frames before this time (s) are used; the later ones give the held-out check.
    n_design, n_local : int
        Points of the global design, and local optimisations from the best of them.
    max_evaluations : int
        A bound on the likelihood evaluations of the local stage (each start).
    objective : {'innovations', 'held-out-markers'}
        What is maximised: the innovation log-likelihood (maximum likelihood: the standard
        errors, AIC and BIC are the classical ones), or the cross-validated predictive density
        of markers left out, ``n_folds`` folds (:func:`held_out_log_score`; the standard
        errors are then from its curvature, and AIC/BIC are of the likelihood at that point).
    progress : callable(n_evaluations, best_objective), optional
    should_stop : callable() -> bool, optional
        Checked before each evaluation; True stops the fit as Ctrl-C does (the best so far,
        ``interrupted`` set).

    workers : int
        Processes that evaluate the objective (:mod:`estimator.fit.workers`, fork only): the
        design, the local searches and the Hessian's points are shared out; the result is
        the one process's.

    A KeyboardInterrupt (Ctrl-C) stops the fit: the best parameters so far are returned,
    with ``interrupted`` set.

    The likelihood is that of every measurement: the chi-square gate is off while fitting (a
    gate that depends on the noise levels being fitted would let a smaller ``sigma_v`` reject
    the measurements that contradict it), and the returned model has ``base``'s gate again.
    """
    t0 = time.perf_counter()
    gate = base.gate_probability
    # the fit decides the material: no identification of mu inside its runs, nor in the fitted model's
    base = base.replace(gate_probability=None, identify_mu=False)
    t = np.asarray(t, dtype=np.float64)
    measured = np.asarray(measured, dtype=np.float64)
    free = tuple(default_free(base) if free is None else free)
    if objective not in OBJECTIVES:
        raise ValueError(f"objective {objective!r}: expected one of {list(OBJECTIVES)}")
    unknown = [name for name in free if name not in FITTABLE]
    if unknown:
        raise ValueError(f"cannot fit {unknown}: the fittable parameters are {list(FITTABLE)}")
    if len(set(free)) != len(free):
        raise ValueError(f"free parameters repeat: {list(free)}")
    if train_until is None:
        train = np.ones(t.size, bool)
    else:
        train = t < train_until
        if train.sum() < 10:
            raise ValueError(f"--train-until {train_until} s leaves {int(train.sum())} frames to fit on")
    if base.acquire_s is not None and any(name in _FREQUENCIES for name in free):
        # the frequencies were not given: they start where the training span's spectrum puts them
        # (find_fundamentals), and, being fitted, are not searched for again during the runs
        meas = list(build(base).measurement)
        found = find_fundamentals(t[train], measured[train][:, meas])
        start = {"omega": hz_to_rad_s(found.cardiac_hz), "acquire_s": None}
        if base.respiratory and found.respiratory_hz is not None:
            start["omega_resp"] = hz_to_rad_s(found.respiratory_hz)
        base = base.replace(**start)
    if "radius_margin" in free and base.radius_margin is None:
        base = base.replace(radius_margin=1.25)
    obj = _Objective(base, build, free, t[train], measured[train], progress, objective, n_folds, should_stop)
    bounds = _bounds(base, free)
    design_box = _bounds(base, free, factor=10.0)
    x0 = np.array([math.log(getattr(base, name)) for name in free])
    interrupted, optimum = False, None
    pool = FitWorkers(obj, workers, should_stop) if workers > 1 and can_fork() else None
    evaluate = (lambda pts: [obj(p) for p in pts]) if pool is None else pool.map
    try:
        # global stage: the start and a scrambled Sobol design over a box (a factor 10 either side)
        lo, hi = np.array(design_box).T
        design = qmc.scale(qmc.Sobol(len(free), scramble=True, seed=seed).random(max(n_design, 1)), lo, hi)
        points = [x0, *design]
        values = evaluate(points)
        order = np.argsort(values)[: max(n_local, 1)]
        # local stage: Powell's derivative-free search within the bounds (the likelihood of these
        # models has ridges and a rough surface on which gradient steps stalled)
        options = {"maxfev": max_evaluations, "xtol": 1e-3, "ftol": 1e-5}
        if pool is None:
            for i in order:
                optimize.minimize(obj, points[i], method="Powell", bounds=bounds, options=options)
        else:
            pool.searches([points[i] for i in order], bounds, options)
        # the Hessian of the objective at the optimum, for the standard errors (below); the
        # optimum is the best before it (a point of the Hessian does not replace it)
        optimum = obj.best
        H = hessian(evaluate, optimum[1]) if optimum[1] is not None else None
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if pool is not None:
            pool.close()
    best_value, best_x = optimum if optimum is not None else obj.best
    if best_x is None:
        raise ValueError("no parameters gave a finite likelihood: the model breaks down on these data")
    fitted_model = obj.model(best_x)
    fitted = obj.build(fitted_model)
    ll, n_obs = log_likelihood(fitted, t[train], measured[train])
    # standard errors from the Hessian of -log L in log space
    warnings = []
    k = len(free)
    se = {name: math.inf for name in free}
    corr = np.full((k, k), np.nan)
    if not interrupted:
        try:
            w, V = np.linalg.eigh(0.5 * (H + H.T))
            good = w > 1e-8 * max(float(np.abs(w).max()), 1e-300)
            # the covariance on the directions the likelihood curves (a pseudo-inverse); a parameter
            # that leans on a flat direction has no standard error
            cov = (V[:, good] / w[good]) @ V[:, good].T
            flat_load = np.abs(V[:, ~good]).max(axis=1) if (~good).any() else np.zeros(k)
            sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
            with np.errstate(invalid="ignore", divide="ignore"):
                corr = cov / np.outer(sd, sd)
            flat = [free[i] for i in np.flatnonzero(flat_load > 0.3)]
            for i, name in enumerate(free):
                if name not in flat:
                    se[name] = float(sd[i] * getattr(fitted_model, name))   # delta method: d p = p d log p
            if flat:
                warnings.append(f"the likelihood is flat (or curved the wrong way) along {flat}: those parameters "
                                f"are not identifiable from these data (their standard errors are left infinite)")
        except KeyboardInterrupt:
            interrupted = True
    if "rho" in free:
        warnings.append("rho is fitted, but from deflections alone only mu/rho, d/rho and sigma_w/rho are "
                        "identifiable: expect a large standard error and strong correlations")
    elif any(name in free for name in ("mu", "d", "sigma_w")):
        warnings.append(f"rho is fixed at {fitted.rho:g}: from deflections alone only mu/rho, d/rho and "
                        "sigma_w/rho are identifiable")
    for i, name in enumerate(free):
        lo_i, hi_i = bounds[i]
        if min(best_x[i] - lo_i, hi_i - best_x[i]) < 1e-3:
            warnings.append(f"{name} = {getattr(fitted_model, name):.4g} is at the bound of its search range")
        for j in range(i):
            both = math.isfinite(se[name]) and math.isfinite(se[free[j]])
            if both and np.isfinite(corr[i, j]) and abs(corr[i, j]) > 0.95:
                warnings.append(f"{name} and {free[j]} are strongly correlated (r = {corr[i, j]:+.2f}): the data "
                                "hardly tell them apart")
    marker_score = None
    if objective != "innovations":
        warnings.append("the standard errors are from the curvature of the held-out-marker score, not of a "
                        "likelihood: read them as a guide")
        sc, n_sc = held_out_log_score(fitted, t[train], measured[train], n_folds)
        marker_score = sc / n_sc if n_sc and math.isfinite(sc) else None
    elif not interrupted:
        # the check the likelihood cannot make: does the fit predict markers it does not measure
        # better than its start? (a model flexible enough to follow its markers' own errors does not)
        try:
            sc, n_sc = held_out_log_score(fitted, t[train], measured[train], n_folds)
            sc0, _ = held_out_log_score(obj.build(base), t[train], measured[train], n_folds)
        except ValueError:                               # too few markers to leave some out
            sc = sc0 = n_sc = None
        if n_sc:
            marker_score = sc / n_sc if math.isfinite(sc) else None
            if math.isfinite(sc0) and not sc > sc0:
                warnings.append(f"the fitted model predicts markers left out worse than its start (log score "
                                f"{sc / n_sc:.3f} against {sc0 / n_sc:.3f} per value): the likelihood rewards "
                                "following the measured markers' own errors; try the held-out-markers objective")
    held = None
    if (~train).any():
        ll_all, n_all = log_likelihood(fitted, t, measured)
        if n_all > n_obs and math.isfinite(ll_all):
            held = (ll_all - ll) / (n_all - n_obs)
    return FitResult(params=fitted_model.replace(gate_probability=gate), free=free,
                     values={name: float(getattr(fitted_model, name)) for name in free},
                     std_errors=se, log_likelihood=float(ll), held_out_log_likelihood=held, n_observations=n_obs,
                     aic=float(2 * k - 2 * ll), bic=float(k * math.log(max(n_obs, 1)) - 2 * ll),
                     correlations=corr, warnings=warnings, n_evaluations=obj.n,
                     seconds=time.perf_counter() - t0, interrupted=interrupted, objective=objective,
                     marker_score=marker_score)
