"""The compiled backend of the frame loop (:func:`estimator.filter.loop.run_frames`): a whole run
of the ``augmented`` method over measured deflections in the kernel
(:func:`estimator.filter.kernel_run.run_chunk`), chunk by chunk. The rules are the loop's, shared
with the frame-by-frame backend: pauses (:meth:`estimator.ModelParams.is_pause`: the filter starts
afresh after one), the health monitor and its action (:func:`estimator.filter.health.act_on_divergence`)
and the run's online decisions. It returns to Python only where Python must act: a tracked
frequency leaving its bin (:meth:`MembraneEstimator.rebin`), a decision of ``online`` due
(:meth:`estimator.online.Acquisition.decide`), a reset::

    record = run_compiled(est, t, measured, online=acquisition)
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from common.threads import one_blas_thread
from common.units import rad_s_to_hz
from estimator.filter import kalman, kernel, kernel_run
from estimator.filter.estimator import MembraneEstimator
from estimator.filter.frames import FrameRecord, Online
from estimator.filter.health import HealthMonitor, act_on_divergence
from estimator.model.bounds import MAX_GAP_S

__all__ = ["run_compiled", "CHUNK_FRAMES"]


#: Frames per call of the compiled whole-run kernel (the transitions of a chunk's distinct
#: time steps are tabulated for it).
CHUNK_FRAMES = 2048


#: Grid points of the reference fundamental on either side of the current one whose transition
#: tables the kernel gets, so that a tracked frequency's rebin to them stays in compiled code.
GRID_NEIGHBOURS = 3


def run_compiled(est: MembraneEstimator, t, measured, *, online: Online | None = None, keep_covariance: bool = False,
                 should_stop=None, progress=None, store: dict | None = None,
                 read_out: np.ndarray | None = None) -> FrameRecord | None:
    """The whole run in the compiled kernel (see :func:`estimator.filter.loop.run_frames`): chunk
    by chunk, back to Python when a tracked frequency leaves its bin (new transition tables) or
    when a decision of ``online`` is due.

    ``store`` (a dict) is filled with what the smoother's backward pass needs
    (:func:`estimator.filter.kernel_rts.smooth_segment`; ``kind = 'compiled'``): ``P_post`` (F,
    n (n + 1) / 2, each frame's posterior covariance packed, :func:`estimator.filter.kernel_run.pack_lower`),
    the run's transition tables as blocks ``Bd``, ``C``, ``D`` with each frame's entry ``tab`` and
    the frequency columns of ``D`` it filled (``Df``), each frame's update (``m`` measurements:
    ``W``, ``Hb``, ``yb`` from row ``off[k]``, a frame's rows its offered measurements), and
    ``starts``, the first frame of each segment (the run's start, after a pause or a reset, and
    the frame whose posterior a restart replaced: a new model from there on).

    ``read_out`` (sorted marker indices, or None: all) are the markers whose prior and
    posterior the kernel reads out; the others' are NaN."""
    cfg = est.config
    F, n_markers = t.size, cfg.n_markers
    meas = list(cfg.measurement)
    Z = np.ascontiguousarray(measured[:, meas])
    offered = np.isfinite(Z)
    if np.isinf(Z).any():
        raise ValueError("the measured deflections contain infinite values")
    n_fund = 2 if cfg.respiratory else 1
    n_read = n_markers if read_out is None else read_out.size
    ri = est.readout_index
    out = kernel_run.Outputs(
        Hm=np.ascontiguousarray(est.H_markers if read_out is None else est.H_markers[read_out]),
        rcols=est.measurement_columns, prior=np.empty((F, n_read)), prior_std=np.empty((F, n_read)),
        post=np.empty((F, n_read)), post_std=np.empty((F, n_read)), states=np.empty((F, est.n_state)),
        used=np.zeros((F, len(meas)), bool), rejected=np.zeros((F, len(meas)), bool), ll=np.zeros(F),
        nis=np.full(F, np.nan), cov=np.empty((F if keep_covariance else 0, ri.size, ri.size)), cidx=ri,
        omega_hz=np.empty((F, n_fund)), omega_std_hz=np.empty((F, n_fund)), ref_out=np.empty((F, 2)))
    ws = kernel.Workspace(est.n_state, 2 * est.n_ef, len(meas), est.measurement_columns.size, n_read)
    n_keep = F if store is not None else 0
    n, ne, nc = est.n_state, est.n_ef, est.measurement_columns.size
    ng = max(n - 2 * ne, 1)
    # the smoother's stores: a frame's rows of the update's quantities are its offered
    # measurements (about half of them; no frame has more), P_post one triangle: the memory is
    # what it costs (the first touch of a 160 s run's stores)
    soff = np.zeros(n_keep + 1, np.int64)
    if n_keep:
        np.cumsum(offered.sum(axis=1), out=soff[1:])
    kept = kernel_run.SmootherStore(
        P_post=np.empty((n_keep, n * (n + 1) // 2)), stab=np.zeros(n_keep, np.int64),
        sDf=np.zeros((n_keep, est.n_z, est.n_freq + est.n_rate)), sW=np.empty((soff[-1], n)),
        sHb=np.empty((soff[-1], nc)), sy=np.empty(soff[-1]), sm=np.zeros(n_keep, np.int64), soff=soff)
    tab_sets: list = []                      # the table sets the stores index, each once (by identity)
    tab_at: dict[int, int] = {}
    starts = {0}
    state = kernel_run.FilterState(est.x, est.P, est.P.shape[0])   # the kernel works on the estimator's own state
    data = kernel_run.Measurements(Z, offered, np.ascontiguousarray(est.H), est.measurement_columns,
                                   est.measurement_variance, 0.0 if est.gate_threshold is None else est.gate_threshold)
    Gf = np.ascontiguousarray(est.frequency_generators)
    keys = np.zeros(F, np.int64)
    if F > 1:
        est.dynamics.key(float(np.diff(t).min()))          # checks the steps (finite, not backwards)
        # a step's key in picoseconds; a pause (longer than max_gap_s, at most a day) is never tabulated,
        # so its key is only kept within int64
        keys[1:] = np.round(np.minimum(np.diff(t), 2 * MAX_GAP_S) * 1e12).astype(np.int64)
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
            due = np.inf if online is None else online.next_due(est)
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
            tables_key = (id(est.tables), uniq.tobytes(), *(float(r[0]) for r in refs), float(est.omega_ref[1]))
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
            chunk_tables = kernel_run.ChunkTables(step, Bds, Cs, Ds, Qs, uniq * 1e-12, tab_at.get(id(tables), 0))
            grid = kernel_run.ReferenceGrid(Gf, est.n_rate, est.omega_ref, est.rebin_threshold, grid_step, n0,
                                            len(refs) - 1, band_lo, band_hi)
            done, status = kernel_run.run_chunk(state, data, chunk_tables, grid, out, kept, k, hi, ws)
            if status == 2:
                raise np.linalg.LinAlgError(f"frame {done} (t = {t[done]:.4g} s): {kalman.NOT_POSITIVE_DEFINITE}")
            est.t = float(t[done - 1])
            if status == 1:
                est.rebin()
            acquiring = t[done - 1] >= due
            restarted = False
            if acquiring:
                j = done
                u = np.where(out.used[seg0:j] if data.gate > 0 else offered[seg0:j], Z[seg0:j], np.nan)
                restarted = online.decide(est, float(t[j - 1]), t[seg0:j], u,
                                          np.where(offered[seg0:j], Z[seg0:j], np.nan))
                if restarted:                           # a new model from this frame's posterior on (an
                    starts.add(done - 1)                # agreeing acquisition keeps it: the numpy path's rule)
            if status == 1 or acquiring:                # recorded as the frame-by-frame path does
                if n_keep:
                    kernel_run.pack_lower(est.P, kept.P_post[done - 1])
                out.states[done - 1] = est.x
                out.omega_hz[done - 1] = rad_s_to_hz(est.omegas[:n_fund])
                out.omega_std_hz[done - 1] = rad_s_to_hz(est.omegas_std[:n_fund])
                out.ref_out[done - 1] = est.omega_ref
            if restarted:                               # a restart re-filters the span: new modes too
                out.post[done - 1], out.post_std[done - 1] = est.deflection_at(out.Hm)
                if keep_covariance:
                    out.cov[done - 1] = est.P[np.ix_(ri, ri)]
            finite = np.isfinite(out.states[k:done]).all(axis=1)
            finite[-1] &= bool(np.isfinite(est.P.diagonal()).all())
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)          # a frame with no marker: all NaN
                post_max = np.nan_to_num(np.nanmax(np.abs(out.post[k:done]), axis=1), nan=0.0)
            diverged = monitor.check_frames(k, t[k:done], out.nis[k:done], out.used[k:done].sum(axis=1), post_max,
                                            finite)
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
    used[:, meas], rejected[:, meas] = out.used, out.rejected
    prior, prior_std, post, post_std = out.prior, out.prior_std, out.post, out.post_std
    if read_out is not None:                                  # the markers not read out: NaN
        prior, prior_std, post, post_std = (_at_markers(a, read_out, n_markers) for a in (prior, prior_std, post, post_std))
    if store is not None:
        Bd, C, D = (np.concatenate([ts[i] for ts in tab_sets]) if tab_sets else np.empty((0, *shape))
                    for i, shape in enumerate([(4, ne), (2 * ne, ng), (ng, ng)]))
        store.update(kind="compiled", P_post=kept.P_post, Bd=Bd, C=C, D=D, tab=kept.stab, Df=kept.sDf, W=kept.sW,
                     Hb=kept.sHb, yb=kept.sy, m=kept.sm, off=soff, starts=sorted(starts))
    return FrameRecord(t=t, prior_mm=prior, prior_std_mm=prior_std, posterior_mm=post, posterior_std_mm=post_std,
                       used=used, rejected=rejected, log_likelihood=out.ll, nis=out.nis, states=out.states,
                       alpha_cov=out.cov if keep_covariance else None, omega_hz=out.omega_hz,
                       omega_std_hz=out.omega_std_hz, omega_ref=out.ref_out, health=monitor.codes,
                       health_events=tuple(monitor.events))


def _at_markers(a: np.ndarray, read_out: np.ndarray, n_markers: int) -> np.ndarray:
    """(F, n_markers), ``a``'s columns at the markers ``read_out``, NaN elsewhere."""
    res = np.full((a.shape[0], n_markers), np.nan)
    res[:, read_out] = a
    return res


def _steps(step_chunk: np.ndarray, k: int, hi: int, F: int) -> np.ndarray:
    """The table index of every frame (the kernel reads frames k .. hi - 1; frame 0 has none)."""
    step = np.full(F, -1, np.int64)
    step[k:hi] = step_chunk.astype(np.int64)
    if k == 0:
        step[0] = -1
    return step
