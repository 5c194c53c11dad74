"""A whole run of the estimator over the frames of a recording or a tracks file.

:func:`run_filter` runs the frame loop (:func:`estimator.filter.loop.run_frames`, compiled where
it applies) with the run's acquisition (:class:`estimator.online.Acquisition`), then makes the
predictions ahead and ``locked`` from the recorded posterior states (:func:`estimator.run.ahead.ahead_and_lock`,
by the rule of the results format, :func:`lead_source_frames`), all in a :class:`FilterRun`::

    run = run_filter(config, t, measured_mm, horizons_s=(0.05, 0.1, 0.2))
    run.ahead_mm[1]          # each frame predicted 0.1 s before, mm
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimator.filter.estimator import modal_std, readout_index
from estimator.filter.frames import Measure
from estimator.filter.loop import run_frames
from estimator.model.config import MembraneConfig
from estimator.online.acquisition import Acquisition
from estimator.run.ahead import ahead_and_lock, ahead_predictions
from estimator.run.horizon import RunHistory, lead_source_frames, regime_starts

__all__ = ["FilterRun", "run_filter", "filter_run_of", "ahead_predictions", "lead_source_frames", "deflection_series", "point_rows",
           "readout_index"]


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


def run_filter(config: MembraneConfig, t: np.ndarray, measured: np.ndarray | None = None, *,
               measure: Measure | None = None, horizons_s, keep_covariance: bool = False, should_stop=None,
               progress=None, backend: str | None = None, read_out=None, store: dict | None = None) -> FilterRun | None:
    """Run the filter over all frames.

    With the measured deflections given as an array and the ``augmented`` method, the whole
    run is one call of the compiled kernel (in chunks of frames, with ``should_stop`` and
    ``progress`` between chunks); otherwise frame by frame (:func:`estimator.filter.loop.run_frames`).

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
        Leads of ``ahead_mm``, s (the run plan's, :mod:`app.pipeline.plan`; empty: none).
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
    store : dict, optional
        Filled with what the RTS smoother's backward pass needs (:mod:`estimator.run.smoother`).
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
    done = run_frames(config, t, measured, measure=measure, new_online=Acquisition, backend=backend,
                      keep_covariance=keep_covariance, should_stop=should_stop, progress=progress,
                      read_out=read_out, store=store)
    if done is None:
        return None
    est, acquisition, rec = done
    return filter_run_of(config, est, acquisition, rec, horizons_s)


def filter_run_of(config: MembraneConfig, est, acquisition, rec, horizons_s) -> FilterRun:
    """The :class:`FilterRun` of a frame loop's record ``rec`` (:class:`estimator.filter.frames.FrameRecord`)
    of a run of ``config`` that ended with ``est`` and its ``acquisition``: the predictions ahead and
    ``locked`` made from it (one home for :func:`run_filter` and a live run's results so far)."""
    t = rec.t
    history = RunHistory.of(config, est, acquisition)
    horizons = np.asarray(horizons_s, dtype=np.float64).reshape(-1)
    ahead, locked = ahead_and_lock(est, history, t, rec.states, rec.posterior_mm, rec.omega_hz, rec.omega_ref,
                                   horizons, dynamics_before=acquisition.dynamics_before)
    return FilterRun(config=config, t=t, prior_mm=rec.prior_mm, prior_std_mm=rec.prior_std_mm,
                     posterior_mm=rec.posterior_mm, posterior_std_mm=rec.posterior_std_mm, horizons_s=horizons,
                     ahead_mm=ahead, used=rec.used, rejected=rec.rejected, log_likelihood=rec.log_likelihood,
                     states=rec.states, alpha_cov=rec.alpha_cov, omega_hz=rec.omega_hz, omega_std_hz=rec.omega_std_hz,
                     omega_ref=rec.omega_ref, nis=rec.nis, gaps=tuple(est.gaps), health=rec.health,
                     health_events=rec.health_events, locked=locked, regime_starts=regime_starts(history),
                     mu_identified=tuple(acquisition.mu_identified))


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
