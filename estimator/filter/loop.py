"""The frame loop: each frame it predicts (the prior at every marker), obtains the frame's measured
deflections (from an array, or from a callback that tracks the frame's images with that prior,
Fig. 4 of the paper), updates, and records (a :class:`FrameRecord`).

:func:`run_frames` is the one entry: the whole run in the compiled kernel
(:func:`estimator.filter.compiled.run_compiled`) where the measurements are an array and the
method is ``augmented``, else frame by frame here (:func:`step_frames`). The two backends follow
the same rules, each written once: pauses (:meth:`estimator.ModelParams.is_pause`), the health
monitor's action (:func:`act_on_divergence`), and the run's online decisions, which a loop hands
to its ``online`` object where they are due (:class:`Online`; :class:`estimator.online.Acquisition`
is the run's). A transition without the kernel's block structure
(:class:`estimator.model.blocks.NotBlockStructured`) runs frame by frame from the start::

    est, online, record = run_frames(config, t, measured, new_online=Acquisition)
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from common.threads import one_blas_thread
from common.units import rad_s_to_hz
from estimator.filter.compiled import run_compiled
from estimator.filter.estimator import MembraneEstimator
from estimator.filter.frames import FrameRecord, Measure, Online, StoreTooLarge
from estimator.filter.health import HealthMonitor, act_on_divergence
from estimator.model.blocks import NotBlockStructured
from estimator.model.config import MembraneConfig

__all__ = ["filter_span", "run_frames", "step_frames"]

def run_frames(config: MembraneConfig, t: np.ndarray, measured: np.ndarray | None = None, *,
               measure: Measure | None = None, new_online: Callable[[MembraneConfig], Online] | None = None,
               backend: str | None = None, keep_covariance: bool = False, should_stop=None, progress=None,
               read_out: np.ndarray | None = None, store: dict | None = None):
    """A run of a new :class:`MembraneEstimator` of ``config`` over the frames at ``t``.

    ``measured`` (F, n_markers; NaN where missing) or ``measure`` (:data:`Measure`) give each
    frame's deflections; ``new_online(config)`` makes the run's online decisions (None: none);
    ``read_out`` (sorted marker indices) the markers read out; ``store`` (a dict) is filled with
    what the RTS smoother's backward pass needs (its ``kind`` says which backend filled it).
    ``should_stop`` (checked every 64 frames, or between chunks) returning True abandons the run.

    Returns ``(est, online, record)`` (the estimator at the run's end, its online decisions and
    the :class:`FrameRecord`), or None where it was stopped.
    """
    est = MembraneEstimator(config, backend=backend)
    if measured is not None and est.backend == "numba" and config.method == "augmented":
        online = None if new_online is None else new_online(config)
        try:
            record = run_compiled(est, t, measured, online=online, keep_covariance=keep_covariance,
                                  should_stop=should_stop, progress=progress, store=store, read_out=read_out)
            return None if record is None else (est, online, record)
        except NotBlockStructured:        # a transition without the block structure: frame by frame
            est = MembraneEstimator(config, backend="numpy")
            if store is not None:
                limit = store.get("max_bytes")
                store.clear()
                if limit is not None:
                    store["max_bytes"] = limit
    if measure is None:
        measure = lambda k, prior, std: measured[k]  # noqa: E731
    online = None if new_online is None else new_online(config)
    record = step_frames(est, t, measure, online=online, keep_covariance=keep_covariance, should_stop=should_stop,
                         progress=progress, read_out=read_out, store=store)
    return None if record is None else (est, online, record)


def step_frames(est: MembraneEstimator, t: np.ndarray, measure: Measure, *, online: Online | None = None,
                keep_covariance: bool = False, should_stop=None, progress=None, read_out=None,
                store: dict | None = None) -> FrameRecord | None:
    """The frame-by-frame backend of :func:`run_frames` on ``est`` (see there). With ``store`` it
    keeps each frame's posterior, prior and transition for the numpy RTS smoother
    (``kind = 'numpy'``: ``x``, ``P``, ``x_prior``, ``P_prior``, ``Phi``, and ``starts``, the first
    frame of each segment: the run's start, a restart of the excitation, a pause)."""
    c = est.config
    F, n = t.size, c.n_markers
    meas = list(c.measurement)
    prior, prior_std = np.empty((F, n)), np.empty((F, n))
    post, post_std = np.empty((F, n)), np.empty((F, n))
    used, rejected = np.zeros((F, n), bool), np.zeros((F, n), bool)
    ll, nis = np.zeros(F), np.full(F, np.nan)
    states = np.empty((F, est.n_state))
    ri = np.ix_(est.readout_index, est.readout_index)
    cov = np.empty((F, est.readout_index.size, est.readout_index.size)) if keep_covariance else None
    n_fund = 2 if c.respiratory else 1
    omega_hz, omega_std_hz, omega_ref = np.empty((F, n_fund)), np.empty((F, n_fund)), np.empty((F, 2))
    if store is not None:
        ns = est.n_state
        need = 24 * F * ns * ns
        if need > store.get("max_bytes", np.inf):
            raise StoreTooLarge(f"smoothing {F} frames of {ns} states frame by frame needs {need / 1e9:.1f} GB (more "
                                f"than {store['max_bytes'] / 1e9:.1f} GB): smooth shorter spans, or run without "
                                "smoothing")
        store.update(kind="numpy", x=np.empty((F, ns)), x_prior=np.empty((F, ns)), P=np.empty((F, ns, ns)),
                     P_prior=np.empty((F, ns, ns)), Phi=np.empty((F, ns, ns)), starts=[0])
    monitor = HealthMonitor(F)
    with one_blas_thread():
        for k in range(F):
            if k % 64 == 0:
                if should_stop is not None and should_stop():
                    return None
                if progress is not None:
                    progress(k, F)
            if store is not None:
                if k:
                    store["Phi"][k] = est.transition(t[k] - t[k - 1])[0]
                store["x_prior"][k], store["P_prior"][k] = est.prior(t[k])
                ref = est.omega_ref.copy()
            prior[k], prior_std[k] = est.estimate(t[k], return_std=True)
            u = measure(k, prior[k], prior_std[k])[meas]
            report = est.update(u, None, t[k])
            restarted = online is not None and online.offer(est, float(t[k]), np.where(report.used, u, np.nan), u)
            post[k], post_std[k] = est.deflection_at(est.H_markers)
            used[k, meas], rejected[k, meas] = report.used, report.rejected
            ll[k], nis[k] = report.log_likelihood, report.nis
            states[k] = est.x
            if cov is not None:
                cov[k] = est.P[ri]
            omega_hz[k] = rad_s_to_hz(est.omegas[:n_fund])
            omega_std_hz[k] = rad_s_to_hz(est.omegas_std[:n_fund])
            omega_ref[k] = est.omega_ref
            if store is not None:
                _keep_for_smoother(store, est, k, ref, restarted or (bool(k) and bool(c.is_pause(t[k] - t[k - 1]))))
            finite = bool(np.isfinite(est.x).all() and np.isfinite(np.diag(est.P)).all())
            reason = monitor.check(k, float(t[k]), nis[k], int(used[k].sum()),
                                   float(np.nanmax(np.abs(post[k]), initial=0.0)), finite)
            if reason is not None:
                act_on_divergence(est, monitor, k, t, reason)
        if progress is not None:
            progress(F, F)
    if read_out is not None:
        others = np.setdiff1d(np.arange(n), read_out)
        for a in (prior, prior_std, post, post_std):
            a[:, others] = np.nan
    return FrameRecord(t=t, prior_mm=prior, prior_std_mm=prior_std, posterior_mm=post, posterior_std_mm=post_std,
                       used=used, rejected=rejected, log_likelihood=ll, nis=nis, states=states, alpha_cov=cov,
                       omega_hz=omega_hz, omega_std_hz=omega_std_hz, omega_ref=omega_ref, health=monitor.codes,
                       health_events=tuple(monitor.events))


def _keep_for_smoother(store: dict, est: MembraneEstimator, k: int, ref: np.ndarray, new_segment: bool) -> None:
    """Frame ``k``'s posterior for the numpy smoother, its prior expressed as a deviation from the
    reference after the update (a tracked frequency's rebin moved it: the prior's frequency state is
    relative to the old one), and a new segment where the excitation restarted or a pause was."""
    for i in np.flatnonzero(est.omega_ref[: est.n_freq] != ref[: est.n_freq]):
        store["x_prior"][k, est.n_base + i] -= est.omega_ref[i] - ref[i]
    if new_segment and k:
        store["starts"].append(k)          # a new model from this frame's posterior on, or a fresh start
    store["x"][k], store["P"][k] = est.x, est.P


def filter_span(config: MembraneConfig, ts: np.ndarray, measured: np.ndarray, backend: str | None = None):
    """A new :class:`MembraneEstimator` of ``config`` (no online decisions) run over a span's
    deflections of every marker ``measured`` (F, n_markers; NaN where missing) at ``ts``: returns
    the estimator (its state the one at ``ts[-1]``) and the :class:`FrameRecord`."""
    est, _, record = run_frames(config, ts, measured, backend=backend)
    return est, record
