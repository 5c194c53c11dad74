"""The predictions ahead of a finished run and ``locked``.

:func:`ahead_predictions` predicts each frame from the posterior state of the frame the results'
horizon rule gives (:func:`estimator.run.horizon.lead_source_frames`) by the model's exact
transition; :func:`ahead_and_lock` combines them with the motion a whole number of periods before
(:func:`estimator.run.horizon.safe_ahead`) and says where the run is ``locked``::

    ahead, locked = ahead_and_lock(est, history, t, states, posterior, omega_hz, omega_ref, (0.1,))
"""

from __future__ import annotations

import numpy as np

from common.threads import one_blas_thread
from common.units import period_s
from estimator.filter.estimator import MembraneEstimator
from estimator.run.horizon import RunHistory, frequency_known, lead_source_frames, locked_frames, safe_ahead

__all__ = ["ahead_and_lock", "ahead_predictions"]


def ahead_and_lock(est: MembraneEstimator, history: RunHistory, t, states, posterior, omega_hz, omega_ref,
                   horizons_s, dynamics_before=()):
    """The predictions ahead and ``locked`` of a finished run (of ``est``, with its ``history``):
    the model's predictions combined with the motion a whole number of periods before, by
    :func:`estimator.run.horizon.safe_ahead`, at every frame, not only where they were made from
    an unlocked frame (weighted by their errors over the last period, the two beat the filter's own
    prediction in locked stretches too). ``locked`` says where the filter has its frequencies."""
    locked = locked_frames(t, history, omega_hz)
    if not np.size(horizons_s):                          # nothing ahead asked for (a fit's runs)
        return np.empty((0, t.size, est.config.n_markers)), locked
    model = ahead_predictions(est, t, states, horizons_s, omega_ref=omega_ref, dynamics_before=dynamics_before)
    ahead = safe_ahead(t, model, posterior, None, omega_hz, horizons_s, history.reinit_times,
                       frequency_known(t, history), period_s(history.config.omega),
                       restart_times=history.restart_times)
    return ahead, locked


def ahead_predictions(est: MembraneEstimator, t: np.ndarray, states: np.ndarray, horizons_s, *,
                      omega_ref: np.ndarray | None = None, dynamics_before=()) -> np.ndarray:
    """Predictions of frame k from the data up to ``t_k - h`` for each horizon ``h``.

    The prediction starts from the posterior state of the frame ``j`` that
    :func:`lead_source_frames` gives and uses the model and, for ``setpoint``, the
    excitation fitted at ``j``, at the reference fundamentals of frame ``j`` (``omega_ref``,
    (F, 2), when they moved during the run), by the model the source frame's posterior is of
    (``dynamics_before``: ``(t, dynamics)`` of each switch of the model, the estimator's own after
    the last). NaN where there is no such frame.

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
    # switches it from the acquisition's frame on, estimator.online.acquisition.Acquisition)
    switches = list(dynamics_before)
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
