"""The compiled backend of the one frame loop (:func:`estimator.run.filter_run.run_filter`): a whole run of
the ``augmented`` method over measured deflections in the kernel (:func:`estimator.filter.kernel_run.run`),
chunk by chunk. The rules are the loop's, shared with the frame-by-frame backend: pauses
(:meth:`estimator.ModelParams.is_pause`: the filter starts afresh after one), the health monitor
and its action (:func:`estimator.run.filter_run.act_on_divergence`), the predictions ahead and ``locked``
(:func:`estimator.run.filter_run.ahead_and_lock`). It returns to Python only where the estimator's own
methods must act: a tracked frequency leaving its bin (:meth:`MembraneEstimator.rebin`), an
acquisition due (:meth:`MembraneEstimator.acquire`), a reset.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from common.units import rad_s_to_hz
from estimator.filter import kalman
from estimator.filter.estimator import MembraneEstimator
from estimator.filter.health import HealthMonitor
from estimator.run.filter_run import FilterRun, act_on_divergence, ahead_and_lock, one_blas_thread
from estimator.run.horizon import regime_starts

__all__ = ["run_compiled", "CHUNK_FRAMES"]


#: Frames per call of the compiled whole-run kernel (the transitions of a chunk's distinct
#: time steps are tabulated for it).
CHUNK_FRAMES = 2048


#: Grid points of the reference fundamental on either side of the current one whose transition
#: tables the kernel gets, so that a tracked frequency's rebin to them stays in compiled code.
GRID_NEIGHBOURS = 3


def run_compiled(est: MembraneEstimator, t, measured, horizons_s, keep_covariance, should_stop, progress,
                  store: dict | None = None, read_out: np.ndarray | None = None):
    """The whole run in the compiled kernel (see :func:`run_filter`): chunk by chunk, back to
    Python when a tracked frequency leaves its bin (new transition tables) or when the
    fundamentals are due to be acquired.

    ``store`` (a dict) is filled with what the smoother's backward pass needs
    (:func:`estimator.filter.kernel_rts.smooth_segment`): ``P_post`` (F, n (n + 1) / 2, each frame's
    posterior covariance packed, :func:`estimator.filter.kernel_run.pack_lower`), the run's transition
    tables as blocks ``Bd``, ``C``, ``D`` with each frame's entry ``tab`` and the frequency columns
    of ``D`` it filled (``Df``), each frame's update (``m`` measurements: ``W``, ``Hb``, ``yb``
    from row ``off[k]``, a frame's rows its offered measurements), and
    ``starts``, the first frame of each segment (the run's start, after a pause or a reset, and
    the frame whose posterior an acquisition replaced: a new model from there on).

    ``read_out`` (sorted marker indices, or None: all) are the markers whose prior and
    posterior the kernel reads out (:func:`run_filter`'s); the others' are NaN."""
    from estimator.filter import kernel, kernel_run

    cfg = est.config
    F, n_markers = t.size, cfg.n_markers
    meas = list(cfg.measurement)
    Z = np.ascontiguousarray(measured[:, meas])
    offered = np.isfinite(Z)
    if np.isinf(Z).any():
        raise ValueError("the measured deflections contain infinite values")
    n_fund = 2 if cfg.respiratory else 1
    n_read = n_markers if read_out is None else read_out.size
    prior, prior_std = np.empty((F, n_read)), np.empty((F, n_read))
    post, post_std = np.empty((F, n_read)), np.empty((F, n_read))
    used_m, rejected_m = np.zeros((F, len(meas)), bool), np.zeros((F, len(meas)), bool)
    ll, nis = np.zeros(F), np.full(F, np.nan)
    states = np.empty((F, est.n_state))
    ri = est.readout_index
    cov = np.empty((F if keep_covariance else 0, ri.size, ri.size))
    omega_hz, omega_std_hz, omega_ref = np.empty((F, n_fund)), np.empty((F, n_fund)), np.empty((F, 2))
    ws = kernel.Workspace(est.n_state, 2 * est.n_ef, len(meas), est.measurement_columns.size, n_read)
    n_keep = F if store is not None else 0
    n, ne, nc = est.n_state, est.n_ef, est.measurement_columns.size
    ng = max(n - 2 * ne, 1)
    # the smoother's stores: a frame's rows of the update's quantities are its offered
    # measurements (about half of them; no frame has more), P_post one triangle: the memory is
    # what it costs (the first touch of a 160 s run's stores)
    P_post = np.empty((n_keep, n * (n + 1) // 2))
    stab, sDf = np.zeros(n_keep, np.int64), np.zeros((n_keep, est.n_z, est.n_freq + est.n_rate))
    tab_sets: list = []                      # the table sets the stores index, each once (by identity)
    tab_at: dict[int, int] = {}
    soff = np.zeros(n_keep + 1, np.int64)
    if n_keep:
        np.cumsum(offered.sum(axis=1), out=soff[1:])
    sW, sHb, sy = np.empty((soff[-1], n)), np.empty((soff[-1], nc)), np.empty(soff[-1])
    sm = np.zeros(n_keep, np.int64)
    starts = {0}
    x, P = est.x, est.P                      # the kernel works on the estimator's own state
    gate = 0.0 if est.gate_threshold is None else est.gate_threshold
    H, cols = np.ascontiguousarray(est.H), est.measurement_columns
    Hm = np.ascontiguousarray(est.H_markers if read_out is None else est.H_markers[read_out])
    Gf = np.ascontiguousarray(est.frequency_generators)
    keys = np.zeros(F, np.int64)
    if F > 1:
        est.dynamics.key(float(np.diff(t).min()))          # checks the steps (finite, not backwards)
        keys[1:] = np.round(np.diff(t) * 1e12).astype(np.int64)
    est.start_segment(float(t[0]))
    monitor = HealthMonitor(F)
    stacked: dict = {}                        # the kernel's table sets by step keys and references
    # acting on a divergence needs the run back in Python soon after it: short chunks then
    chunk = CHUNK_FRAMES if cfg.on_divergence == "warn" else 64
    k = seg0 = 0                              # seg0: the first frame after the last long pause
    fresh = False                             # the filter was just reset: no prediction into the next frame
    with one_blas_thread():
        while k < F:
            if should_stop is not None and should_stop():
                return None
            if progress is not None:
                progress(k, F)
            if k and cfg.is_pause(t[k] - t[k - 1]):      # a long pause before frame k: start afresh
                est.t = float(t[k - 1])
                est.reinitialise()
                est.start_segment(float(t[k]))
                seg0 = k
            hi = min(F, k + chunk)
            later = np.flatnonzero(cfg.is_pause(np.diff(t[k:hi])))
            if later.size:                                 # the chunk ends before the next pause
                hi = k + int(later[0]) + 1
            due = est.next_acquisition
            if np.isfinite(due):                       # stop after the frame at which it is due
                hi = max(k + 1, min(hi, int(np.searchsorted(t, due, side="left")) + 1))
            gap_start = (bool(k) and bool(cfg.is_pause(t[k] - t[k - 1]))) or fresh
            fresh = False
            chunk_keys = keys[k:hi].copy()
            if gap_start:
                chunk_keys[0] = 0                          # the pause's step is not tabulated (not taken)
            uniq, step = np.unique(chunk_keys, return_inverse=True)
            # the tables at the current reference, then at the grid points around it (a rebin to
            # one of them stays in the kernel)
            refs = [est.omega_ref.copy()]
            grid_step, n0 = est.rebin_step, 0
            if est.n_freq == 1:
                n_c = math.floor(est.omega_ref[0] / grid_step + 0.5)
                n0 = n_c - GRID_NEIGHBOURS
                refs += [np.array([grid_step * n, est.omega_ref[1]]) for n in range(n0, n_c + GRID_NEIGHBOURS + 1)]
            tables_key = (id(est.dynamics), uniq.tobytes(), *(float(r[0]) for r in refs), float(est.omega_ref[1]))
            tables = stacked.get(tables_key)
            if tables is None:                     # the same tables again after a revisit: stacked once
                blocks = [est.kernel_blocks(key * 1e-12, ref) for ref in refs for key in uniq]
                tables = tuple(np.ascontiguousarray(np.stack([b[i] for b in blocks])) for i in range(4))
                if len(stacked) >= 64:
                    stacked.pop(next(iter(stacked)))
                stacked[tables_key] = tables
            Bds, Cs, Ds, Qs = tables
            if n_keep and id(tables) not in tab_at:        # kept alive in tab_sets: ids stay unique
                tab_at[id(tables)] = sum(b.shape[0] for b, _, _ in tab_sets)
                tab_sets.append((Bds, Cs, Ds))
            band_lo, band_hi = est.rebin_band(0)
            step = _steps(step, k, hi, F)
            if gap_start:
                step[k] = -1                               # no prediction across the pause
                starts.add(k)
            dts = uniq * 1e-12
            done, status = kernel_run.run(
                x, P, P.shape[0], Z, offered, step, Bds, Cs, Ds, Qs, dts, Gf, est.n_rate, est.omega_ref,
                est.rebin_threshold, grid_step, n0, len(refs) - 1, band_lo, band_hi, omega_ref, H,
                cols, est.measurement_variance, gate, Hm, cols, prior, prior_std, post, post_std, states, used_m,
                rejected_m, ll, nis, cov, ri, omega_hz, omega_std_hz, P_post, stab, sDf, tab_at.get(id(tables), 0),
                sW, sHb, sy, sm, soff, k, hi, *ws.args())
            if status == 2:
                raise np.linalg.LinAlgError(f"frame {done} (t = {t[done]:.4g} s): {kalman.NOT_POSITIVE_DEFINITE}")
            est.t = float(t[done - 1])
            if status == 1:
                est.rebin()
            acquiring = t[done - 1] >= due
            if acquiring:
                j, restarts = done, est.n_restarts
                u = np.where(used_m[seg0:j] if gate > 0 else offered[seg0:j], Z[seg0:j], np.nan)
                est.acquire(float(t[j - 1]), t[seg0:j], u, np.where(offered[seg0:j], Z[seg0:j], np.nan))
                if est.n_restarts != restarts:          # a new model from this frame's posterior on (an
                    starts.add(done - 1)                # agreeing acquisition keeps it: the numpy path's rule)
            if status == 1 or acquiring:                # recorded as the frame-by-frame path does
                if n_keep:
                    kernel_run.pack_lower(est.P, P_post[done - 1])
                states[done - 1] = est.x
                omega_hz[done - 1] = rad_s_to_hz(est.omegas[:n_fund])
                omega_std_hz[done - 1] = rad_s_to_hz(est.omegas_std[:n_fund])
                omega_ref[done - 1] = est.omega_ref
            if acquiring and est.n_restarts != restarts:     # a restart re-filters the span: new modes too
                post[done - 1], post_std[done - 1] = est.deflection_at(Hm)
                if keep_covariance:
                    cov[done - 1] = est.P[np.ix_(ri, ri)]
            finite = np.isfinite(states[k:done]).all(axis=1)
            finite[-1] &= bool(np.isfinite(P.diagonal()).all())
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)          # a frame with no marker: all NaN
                post_max = np.nan_to_num(np.nanmax(np.abs(post[k:done]), axis=1), nan=0.0)
            diverged = monitor.check_frames(k, t[k:done], nis[k:done], used_m[k:done].sum(axis=1), post_max, finite)
            if diverged is not None and cfg.on_divergence != "warn":
                i, reason = diverged
                if cfg.on_divergence == "stop":
                    act_on_divergence(est, monitor, i, t, reason)
                act_on_divergence(est, monitor, done - 1, t, reason)     # the reset takes effect at the chunk's end
                fresh, seg0 = True, done
                if done < F:
                    est.start_segment(float(t[done]))
            k = done
        if progress is not None:
            progress(F, F)
    used, rejected = np.zeros((F, n_markers), bool), np.zeros((F, n_markers), bool)
    used[:, meas], rejected[:, meas] = used_m, rejected_m
    if read_out is not None:                                  # the markers not read out: NaN
        prior, prior_std, post, post_std = (_at_markers(a, read_out, n_markers) for a in (prior, prior_std, post, post_std))
    if store is not None:
        Bd, C, D = (np.concatenate([ts[i] for ts in tab_sets]) if tab_sets else np.empty((0, *shape))
                    for i, shape in enumerate([(4, ne), (2 * ne, ng), (ng, ng)]))
        store.update(P_post=P_post, Bd=Bd, C=C, D=D, tab=stab, Df=sDf, W=sW, Hb=sHb, yb=sy, m=sm, off=soff,
                     starts=sorted(starts))
    ahead, locked = ahead_and_lock(est, t, states, post, omega_hz, omega_ref, horizons_s)
    return FilterRun(config=cfg, t=t, prior_mm=prior, prior_std_mm=prior_std, posterior_mm=post,
                     posterior_std_mm=post_std, horizons_s=np.asarray(horizons_s, dtype=np.float64).reshape(-1),
                     ahead_mm=ahead, locked=locked, used=used,
                     rejected=rejected, log_likelihood=ll, states=states, alpha_cov=cov if keep_covariance else None,
                     omega_hz=omega_hz, omega_std_hz=omega_std_hz, omega_ref=omega_ref, nis=nis, gaps=tuple(est.gaps),
                     health=monitor.codes, health_events=tuple(monitor.events), regime_starts=regime_starts(est),
                     mu_identified=tuple(est.mu_identified))


def _at_markers(a: np.ndarray, read_out: np.ndarray, n_markers: int) -> np.ndarray:
    """(F, n_markers), ``a``'s columns at the markers ``read_out``, NaN elsewhere."""
    out = np.full((a.shape[0], n_markers), np.nan)
    out[:, read_out] = a
    return out


def _steps(step_chunk: np.ndarray, k: int, hi: int, F: int) -> np.ndarray:
    """The table index of every frame (the kernel reads frames k .. hi - 1; frame 0 has none)."""
    step = np.full(F, -1, np.int64)
    step[k:hi] = step_chunk.astype(np.int64)
    if k == 0:
        step[0] = -1
    return step
