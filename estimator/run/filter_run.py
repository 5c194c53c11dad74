"""A whole run of the estimator over the frames of a recording or a tracks file.

:func:`run_filter` is the one frame loop: each frame it predicts (the prior at every
marker), obtains the frame's measured deflections (from an array, or from a callback that
tracks the frame's images with that prior, Fig. 4 of the paper), updates, and records
everything in a :class:`FilterRun`. It has two backends with the same rules: frame by frame
here, and the whole run in the compiled kernel (:mod:`estimator.filter.compiled`) when the
measurements are an array and the method is ``augmented``. The rules they share are written
once: pauses (:meth:`estimator.ModelParams.is_pause`), the health monitor's action
(:func:`act_on_divergence`), and the predictions ahead with ``locked`` (:func:`ahead_and_lock`:
made from the recorded posterior states, :func:`ahead_predictions`, by the rule of the results
format, :func:`lead_source_frames`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from threadpoolctl import ThreadpoolController

from common.units import period_s, rad_s_to_hz
from estimator.filter.estimator import MembraneEstimator, modal_std, readout_index
from estimator.filter.health import RESET, Diverged, HealthMonitor
from estimator.model.config import MembraneConfig
from estimator.run.horizon import frequency_known, lead_source_frames, locked_frames, regime_starts, safe_ahead

__all__ = ["FilterRun", "FilterRecorder", "run_filter", "ahead_predictions", "lead_source_frames", "deflection_series",
           "point_rows", "readout_index",
           "one_blas_thread"]


@dataclass(frozen=True, eq=False)
class FilterRun:
    """What a run of the estimator computed, frame by frame (F frames, n_markers markers).

    Attributes
    ----------
    config : MembraneConfig
    t : ndarray of shape (F,)
    prior_mm, prior_std_mm : ndarray of shape (F, n_markers)
        Prediction for frame k from the data before frame k, and its standard deviation.
    posterior_mm, posterior_std_mm : ndarray of shape (F, n_markers)
        Estimate after frame k's update, and its standard deviation.
    horizons_s : ndarray of shape (H,)
    ahead_mm : ndarray of shape (H, F, n_markers)
        Prediction for frame k from the data up to ``t_k - horizons_s[h]`` (NaN where none).
    used, rejected : ndarray of bool, shape (F, n_markers)
        Measurements that entered the filter, and those the gate rejected (False at
        held-out markers).
    log_likelihood : ndarray of shape (F,)
        Innovation log-likelihood of each update (0 where nothing was measured).
    states : ndarray of shape (F, n_state)
        Posterior mean of the state ``(alpha, alpha', z)`` after each update.
    alpha_cov : ndarray of shape (F, N_R, N_R) or None
        Posterior covariance of the states a point's deflection reads (when asked for): the
        modal amplitudes, then the residual frame's three states when the model has them
        (``MembraneEstimator.readout_index``; rows from :func:`point_rows`).
    omega_hz, omega_std_hz : ndarray of shape (F, n_fund)
        The excitation fundamentals after each update (n_fund = 1: cardiac; 2: cardiac, respiratory)
        and their standard deviations (0 when not tracked), Hz.
    omega_ref : ndarray of shape (F, 2)
        The reference fundamentals of the transition at each frame, rad/s (the predictions
        ahead use them).
    nis : ndarray of shape (F,)
        Normalised innovation squared of each update (NaN where nothing was measured).
    gaps : tuple of float
        Times of the last frame before each pause longer than ``max_gap_s``, after which the
        filter started afresh (:meth:`MembraneEstimator.reinitialise`).
    health : ndarray of int8, shape (F,)
        The health monitor's code per frame (:mod:`estimator.filter.health`: 0 ok, 1 diverged, 2
        re-initialised there).
    health_events : tuple of (frame, t, reason)
        The start of each diverged episode.
    locked : ndarray of bool, shape (F,)
        Where the predictions are forecasts (:func:`locked_frames`); ``ahead_mm`` made from
        other frames is the fallback of :func:`safe_ahead`.
    regime_starts : tuple of float
        Where the run's predictions start afresh (:func:`estimator.run.horizon.regime_starts`): a
        prediction made at a frame at or after one of these times belongs to that regime.
    mu_identified : tuple of (t, mu, mu found, switched)
        Each identification of ``mu`` at an acquisition (:mod:`estimator.online.material`; mu found None:
        not identified); where it switched, the model from then on is ``config`` with that ``mu``
        (``config`` is the model the run started with: run again, it gives this run).
    """

    config: MembraneConfig
    t: np.ndarray
    prior_mm: np.ndarray
    prior_std_mm: np.ndarray
    posterior_mm: np.ndarray
    posterior_std_mm: np.ndarray
    horizons_s: np.ndarray
    ahead_mm: np.ndarray
    used: np.ndarray
    rejected: np.ndarray
    log_likelihood: np.ndarray
    states: np.ndarray
    alpha_cov: np.ndarray | None = None
    omega_hz: np.ndarray | None = None
    omega_std_hz: np.ndarray | None = None
    omega_ref: np.ndarray | None = None
    nis: np.ndarray | None = None
    gaps: tuple = ()
    health: np.ndarray | None = None
    health_events: tuple = ()
    locked: np.ndarray | None = None
    regime_starts: tuple = ()
    mu_identified: tuple = ()

    @property
    def total_log_likelihood(self) -> float:
        return float(self.log_likelihood.sum())


class FilterRecorder:
    """Per-frame outputs of a run, recorded the same way whatever supplies the measurements."""

    def __init__(self, est: MembraneEstimator, n_frames: int, *, keep_covariance: bool = False):
        F, n = n_frames, est.config.n_markers
        self.prior, self.prior_std = np.empty((F, n)), np.empty((F, n))
        self.post, self.post_std = np.empty((F, n)), np.empty((F, n))
        self.used, self.rejected = np.zeros((F, n), bool), np.zeros((F, n), bool)
        self.ll = np.zeros(F)
        self.nis = np.full(F, np.nan)
        self.states = np.empty((F, est.x.size))
        self._ri = np.ix_(est.readout_index, est.readout_index)
        self.cov = np.empty((F, est.readout_index.size, est.readout_index.size)) if keep_covariance else None
        self.meas = list(est.config.measurement)
        self.config = est.config                # the model the run starts with (mu may be identified later)
        n_fund = 2 if est.config.respiratory else 1
        self.omega_hz, self.omega_std_hz = np.empty((F, n_fund)), np.empty((F, n_fund))
        self.omega_ref = np.empty((F, 2))

    def predict(self, k: int, est: MembraneEstimator, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The prior of frame ``k`` at every marker (mean, std), recorded and returned."""
        self.prior[k], self.prior_std[k] = est.estimate(t, return_std=True)
        return self.prior[k], self.prior_std[k]

    def update(self, k: int, est: MembraneEstimator, u_markers: np.ndarray, t: float) -> None:
        """Frame ``k``'s update with the deflections of every marker (only measurement markers are used)."""
        report = est.update(u_markers[self.meas], None, t)
        self.post[k], self.post_std[k] = est.deflection_at(est.H_markers)
        self.used[k, self.meas], self.rejected[k, self.meas] = report.used, report.rejected
        self.ll[k] = report.log_likelihood
        self.nis[k] = report.nis
        self.states[k] = est.x
        if self.cov is not None:
            self.cov[k] = est.P[self._ri]
        n_fund = self.omega_hz.shape[1]
        self.omega_hz[k] = rad_s_to_hz(est.omegas[:n_fund])
        self.omega_std_hz[k] = rad_s_to_hz(est.omegas_std[:n_fund])
        self.omega_ref[k] = est.omega_ref

    def finish(self, est: MembraneEstimator, t: np.ndarray, horizons_s, monitor=None) -> FilterRun:
        horizons = np.asarray(horizons_s, dtype=np.float64).reshape(-1)
        t = np.asarray(t, dtype=np.float64)
        ahead, locked = ahead_and_lock(est, t, self.states, self.post, self.omega_hz, self.omega_ref, horizons)
        return FilterRun(config=self.config, t=t, prior_mm=self.prior,
                         prior_std_mm=self.prior_std, posterior_mm=self.post, posterior_std_mm=self.post_std,
                         horizons_s=horizons, locked=locked,
                         ahead_mm=ahead,
                         used=self.used, rejected=self.rejected, log_likelihood=self.ll, states=self.states,
                         alpha_cov=self.cov, omega_hz=self.omega_hz, omega_std_hz=self.omega_std_hz,
                         omega_ref=self.omega_ref, nis=self.nis, gaps=tuple(est.gaps),
                         health=None if monitor is None else monitor.codes,
                         health_events=() if monitor is None else tuple(monitor.events),
                         regime_starts=regime_starts(est), mu_identified=tuple(est.mu_identified))


def ahead_and_lock(est, t, states, posterior, omega_hz, omega_ref, horizons_s):
    """The predictions ahead and ``locked`` of a finished run (both frame loops end here): the
    model's predictions combined with the motion a whole number of periods before, by
    :func:`estimator.run.horizon.safe_ahead`, at every frame, not only where they were made from an
    unlocked frame: weighted by their errors over the last period, the two beat the filter's own
    prediction in locked stretches too (the robustness matrix's 12 variants, after 3 s, held-out
    markers: 0.1 s ahead 8 % and 0.5 s ahead 11 % better in the median, every variant better;
    drift's 0.5 s 0.395 -> 0.314 mm). ``locked`` still says where the filter has its frequencies."""
    locked = locked_frames(t, est, omega_hz)
    if not np.size(horizons_s):                          # nothing ahead asked for (a fit's runs)
        return np.empty((0, t.size, est.config.n_markers)), locked
    ahead = safe_ahead(t, ahead_predictions(est, t, states, horizons_s, omega_ref=omega_ref), posterior, None,
                       omega_hz, horizons_s, est.reinit_times, frequency_known(t, est), period_s(est.config.omega),
                       restart_times=est.restart_times)
    return ahead, locked


_THREADPOOLS = ThreadpoolController()


def one_blas_thread():
    """A context in which BLAS uses one thread (its threads only slow the filter's small products
    on these 2-core machines); the controller is made once, not per run."""
    return _THREADPOOLS.limit(limits=1, user_api="blas")


#: ``measure(k, prior_mm, prior_std_mm) -> deflection of every marker at frame k (NaN where missing)``
Measure = Callable[[int, np.ndarray, np.ndarray], np.ndarray]


def run_filter(config: MembraneConfig, t: np.ndarray, measured: np.ndarray | None = None, *,
               measure: Measure | None = None, horizons_s=(0.05, 0.1, 0.2), keep_covariance: bool = False,
               should_stop: Callable[[], bool] | None = None, progress: Callable[[int, int], None] | None = None,
               backend: str | None = None, read_out=None) -> FilterRun | None:
    """Run the filter over all frames (the one frame loop of every run).

    With the measured deflections given as an array and the ``augmented`` method, the whole
    run is one call of the compiled kernel (:func:`estimator.filter.kernel_run.run`, in chunks of
    frames, with ``should_stop`` and ``progress`` between chunks); otherwise frame by frame.

    Parameters
    ----------
    config : MembraneConfig
    t : ndarray of shape (F,)
        Frame times, s, increasing.
    measured : ndarray of shape (F, n_markers), optional
        Measured deflection of every marker, NaN where missing; only the measurement
        markers are fed to the filter.
    measure : callable, optional
        Instead of ``measured``: called each frame with the frame index and the prior at
        every marker (mean and std, mm), returns that frame's deflections (the model-guided
        tracking of a recording).
    horizons_s : sequence of float
        Leads of ``ahead_mm``, s.
    keep_covariance : bool
        Also keep ``alpha_cov``, the posterior covariance of the modal amplitudes (and frame
        states) per frame.
    should_stop : callable, optional
        Checked every 64 frames; when it returns True the run stops and None is returned.
    progress : callable(done, total), optional
    read_out : sequence of int, optional
        The markers whose prior and posterior (mean and std) are read out; the others' are NaN
        (and the health monitor's deflection bound sees these only). Default: every marker. A
        fit's held-out score reads only the markers it leaves out (:func:`estimator.fit.identify.held_out_log_score`).
    """
    t = np.asarray(t, dtype=np.float64)
    read_out = _read_out(read_out, config.n_markers)
    if (measured is None) == (measure is None):
        raise ValueError("run_filter needs either the measured deflections or a measure callback")
    if measured is not None:
        measured = np.asarray(measured, dtype=np.float64)
        if measured.shape != (t.size, config.n_markers):
            raise ValueError(f"measured has shape {measured.shape}, expected (F={t.size}, "
                             f"n_markers={config.n_markers})")
        measure = lambda k, prior, std: measured[k]  # noqa: E731
    est = MembraneEstimator(config, backend=backend)
    if measured is not None and est.backend == "numba" and config.method == "augmented":
        try:
            from estimator.filter.compiled import run_compiled

            return run_compiled(est, t, measured, horizons_s, keep_covariance, should_stop, progress,
                                read_out=read_out)
        except ValueError as e:  # a transition without the block structure: the numpy path, frame by frame
            if "block-structured" not in str(e):
                raise
            est = MembraneEstimator(config, backend="numpy")
    rec = FilterRecorder(est, t.size, keep_covariance=keep_covariance)
    monitor = HealthMonitor(t.size)
    with one_blas_thread():
        for k in range(t.size):
            if k % 64 == 0:
                if should_stop is not None and should_stop():
                    return None
                if progress is not None:
                    progress(k, t.size)
            prior, prior_std = rec.predict(k, est, t[k])
            rec.update(k, est, measure(k, prior, prior_std), t[k])
            finite = bool(np.isfinite(est.x).all() and np.isfinite(np.diag(est.P)).all())
            reason = monitor.check(k, float(t[k]), rec.nis[k], int(rec.used[k].sum()),
                                   float(np.nanmax(np.abs(rec.post[k]), initial=0.0)), finite)
            if reason is not None:
                act_on_divergence(est, monitor, k, t, reason)
        if progress is not None:
            progress(t.size, t.size)
        if read_out is not None:
            others = np.setdiff1d(np.arange(config.n_markers), read_out)
            for a in (rec.prior, rec.prior_std, rec.post, rec.post_std):
                a[:, others] = np.nan
        return rec.finish(est, t, horizons_s, monitor)


def _read_out(read_out, n_markers: int) -> np.ndarray | None:
    """``run_filter``'s ``read_out`` checked: None (every marker), or distinct marker indices, sorted."""
    if read_out is None:
        return None
    idx = np.asarray(read_out)
    if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"read_out must be a non-empty sequence of marker indices, got {read_out!r}")
    if idx.min() < 0 or idx.max() >= n_markers or np.unique(idx).size != idx.size:
        raise ValueError(f"read_out must hold distinct marker indices in 0 .. {n_markers - 1}, got {idx.tolist()}")
    return np.sort(idx).astype(np.int64)


def act_on_divergence(est: MembraneEstimator, monitor: HealthMonitor, k: int, t: np.ndarray, reason: str) -> None:
    """The config's ``on_divergence`` at frame ``k``."""
    action = est.config.on_divergence
    if action == "stop":
        raise Diverged(f"frame {k} (t = {t[k]:.4g} s): the filter diverged: {reason} (on_divergence = 'stop')")
    if action == "reset":
        est.reinitialise()
        est.gaps.pop()                                   # a reset, not a pause
        monitor.codes[k] = RESET
        monitor.restart()


def ahead_predictions(est: MembraneEstimator, t: np.ndarray, states: np.ndarray, horizons_s, *,
                      omega_ref: np.ndarray | None = None) -> np.ndarray:
    """Predictions of frame k from the data up to ``t_k - h`` for each horizon ``h``.

    The prediction starts from the posterior state of the frame ``j`` that
    :func:`lead_source_frames` gives and uses the model and, for ``setpoint``, the
    excitation fitted at ``j``, at the reference fundamentals of frame ``j`` (``omega_ref``,
    (F, 2), when they moved during the run). NaN where there is no such frame.

    Returns
    -------
    ndarray of shape (H, F, n_markers)
    """
    horizons = np.asarray(horizons_s, dtype=np.float64).reshape(-1)
    out = np.full((horizons.size, t.size, est.config.n_markers), np.nan)
    # a lead of k frame steps is the one-step transition to the k-th power: one expm per set of
    # fundamentals, not one per fundamentals and horizon (a tracked run moves them hundreds of times)
    steps = np.diff(t)
    step = float(np.median(steps)) if steps.size else 0.0
    uniform = step > 0 and bool(np.all(np.abs(steps - step) <= 1e-9 * step + 4e-12))
    one_step: dict = {}
    # the model of each source frame: the one its posterior is of (mu identified during the run
    # switches it from the acquisition's frame on, estimator.online.acquisition.FrequencyMixin._identify_mu)
    switches = est.dynamics_before
    models = [d for _, d in switches] + [est.dynamics]
    switch_t = np.array([s for s, _ in switches], dtype=np.float64)

    def transition(dyn, key: int, om):
        lead = key * 2e-12
        k = int(round(lead / step)) if uniform else 0
        if k < 1 or k > 4096 or abs(lead - k * step) > 4e-12 * k:   # not a whole number of frame steps
            return dyn.transition(lead, om)
        if (id(dyn), om) not in one_step:
            one_step[id(dyn), om] = dyn.transition(step, om)
        return np.linalg.matrix_power(one_step[id(dyn), om], k)

    with one_blas_thread():
        for h, lead in enumerate(horizons):
            j = lead_source_frames(t, lead)
            # no prediction across a pause longer than max_gap_s (the filter starts afresh after it)
            ok_all = np.flatnonzero((j >= 0) & ~est.config.is_pause(t - t[np.maximum(j, 0)]))
            regime = np.searchsorted(switch_t, t[j[ok_all]], side="right")
            for m in np.unique(regime):
                _ahead_of(out[h], est, models[m], transition, t, j, ok_all[regime == m], states, omega_ref)
    return out


def _ahead_of(out, est, dyn, transition, t, j, ok, states, omega_ref) -> None:
    """:func:`ahead_predictions` of the frames ``ok`` (their source frames ``j[ok]``, of the model
    ``dyn``) into ``out`` (F, n_markers)."""
    n_ef = est.n_ef
    # the actual leads, to 2 ps (round-off of t_k - t_j is not a different step)
    keys = np.round((t[ok] - t[j[ok]]) * 5e11).astype(np.int64)
    if omega_ref is None or np.all(omega_ref == omega_ref[0]):
        groups = [(key, None, ok[keys == key]) for key in np.unique(keys)]
        om0 = None if omega_ref is None else tuple(omega_ref[0])
        groups = [(key, om0, sel) for key, _, sel in groups]
    else:
        okeys = np.round(omega_ref[j[ok]] * 1e9).astype(np.int64)
        combo = np.column_stack([keys, okeys])
        # the frames of each distinct (lead, fundamentals), in np.unique(combo, axis=0)'s order:
        # a stable lexicographic sort and its runs (np.unique on rows sorts a structured view,
        # ten times slower)
        order = np.lexsort(combo.T[::-1])
        srt = combo[order]
        cut = np.flatnonzero(np.any(srt[1:] != srt[:-1], axis=1)) + 1
        groups = [(srt[a, 0], tuple(srt[a, 1:] * 1e-9), ok[idx])
                  for a, idx in zip(np.concatenate([[0], cut]), np.split(order, cut))]
    nbase, s0 = est.n_base, est.static_start
    static = est.H_markers[:, n_ef:]                                            # (n_markers, n_static)
    for key, om, sel in groups:
        om = None if om is None or om == dyn.omegas else om
        G = transition(dyn, int(key), om)[:n_ef].T @ est.psi_markers.T  # (n_base, n_markers)
        out[sel] = states[j[sel], :nbase] @ G
        if static.shape[1]:                     # the static states do not move
            out[sel] += states[j[sel], s0:] @ static.T


def point_rows(config, psi: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """The read-out rows (P, N_R) of membrane points ``xy`` (P, 2) with eigenfunction rows ``psi``
    (P, N_EF): ``psi``, then ``[1, x / a, y / a]`` when the model has the residual frame states
    (a point's deflection in the frame the data were measured in). Columns as ``alpha_cov``'s."""
    psi = np.atleast_2d(np.asarray(psi, float))
    if not config.frame_states:
        return psi
    xy = np.atleast_2d(np.asarray(xy, float))
    a = config.radius_mm
    return np.hstack([psi, np.ones((psi.shape[0], 1)), xy / a])


def deflection_series(run: FilterRun, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Posterior deflection mean (F, P) at points with read-out rows ``rows`` (P, N_R) from
    :func:`point_rows` (or eigenfunction rows (P, N_EF) for a model without frame states), and
    its standard deviation when the run kept ``alpha_cov`` (else None)."""
    rows = np.asarray(rows, float)
    ri = readout_index(run.config, run.states.shape[1])
    if rows.shape[-1] != ri.size:
        raise ValueError(f"deflection_series: rows have {rows.shape[-1]} columns, the run reads {ri.size} states "
                         "(use point_rows)")
    mean = run.states[:, ri] @ rows.T
    std = None if run.alpha_cov is None else modal_std(rows, run.alpha_cov)
    return mean, std
