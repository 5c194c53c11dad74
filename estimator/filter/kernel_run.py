"""The whole run's frame loop in compiled code: predict with the frame's table entry, read out
the prior, update, read out the posterior, record, and move a tracked frequency's reference on
its grid (:func:`run_chunk`). It calls the kernel's steps (:mod:`estimator.filter.kernel`); its
caller is :func:`estimator.filter.compiled.run_compiled`, which hands it a few typed records::

    done, status = run_chunk(state, data, tables, grid, out, store, k0, k1, workspace)

The compiled entry itself takes the records' arrays one by one (numba compiles flat arguments).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from estimator.filter.kernel import HAVE_NUMBA, Workspace

__all__ = ["ChunkTables", "FilterState", "Measurements", "Outputs", "ReferenceGrid", "SmootherStore", "pack_lower",
           "run_chunk"]


class FilterState(NamedTuple):
    """The filter's state, updated in place: mean ``x`` (n,), covariance ``P`` (nf, nf), ``nf``
    filtered states."""
    x: np.ndarray
    P: np.ndarray
    nf: int


class Measurements(NamedTuple):
    """The run's measurements ``Z`` (F, m) and which were ``offered`` (F, m); the measurement
    matrix ``H`` (m, n_cols) on the state columns ``cols``, the noise variance and the gate."""
    Z: np.ndarray
    offered: np.ndarray
    H: np.ndarray
    cols: np.ndarray
    r_var: float
    gate: float


class ChunkTables(NamedTuple):
    """A chunk's transitions: each frame's entry ``step`` (F,; -1: no prediction), the blocks
    ``Bds``, ``Cs``, ``Ds`` and noise ``Qs`` of each entry, the entries' steps ``dts``, s, and the
    chunk's first entry among the run's tables (``tab_base``, for the smoother's store)."""
    step: np.ndarray
    Bds: np.ndarray
    Cs: np.ndarray
    Ds: np.ndarray
    Qs: np.ndarray
    dts: np.ndarray
    tab_base: int


class ReferenceGrid(NamedTuple):
    """The tracked fundamentals: their generators ``Gf`` (n_freq, nz, nz), ``n_rate`` rate states,
    the reference ``omega_ref`` (2,; moved in place), the deviation that rebins, the grid's step,
    its first point ``grid_n0`` and ``n_grid`` points with tables, the band kept, rad/s."""
    Gf: np.ndarray
    n_rate: int
    omega_ref: np.ndarray
    rebin_at: float
    grid_step: float
    grid_n0: int
    n_grid: int
    band_lo: float
    band_hi: float


class Outputs(NamedTuple):
    """What each frame records: the read-out rows ``Hm`` on columns ``rcols``, the prior and
    posterior mean and std there, the states, used and rejected measurements, log-likelihoods,
    NIS, the covariance of the states ``cidx`` (F or 0 rows), the fundamentals and the reference."""
    Hm: np.ndarray
    rcols: np.ndarray
    prior: np.ndarray
    prior_std: np.ndarray
    post: np.ndarray
    post_std: np.ndarray
    states: np.ndarray
    used: np.ndarray
    rejected: np.ndarray
    ll: np.ndarray
    nis: np.ndarray
    cov: np.ndarray
    cidx: np.ndarray
    omega_hz: np.ndarray
    omega_std_hz: np.ndarray
    ref_out: np.ndarray


class SmootherStore(NamedTuple):
    """What the RTS smoother's backward pass needs, F rows (or 0: not kept): see
    :func:`estimator.filter.compiled.run_compiled`."""
    P_post: np.ndarray
    stab: np.ndarray
    sDf: np.ndarray
    sW: np.ndarray
    sHb: np.ndarray
    sy: np.ndarray
    sm: np.ndarray
    soff: np.ndarray


def run_chunk(state: FilterState, data: Measurements, tables: ChunkTables, grid: ReferenceGrid, out: Outputs,
              store: SmootherStore, k0: int, k1: int, ws: Workspace) -> tuple[int, int]:
    """Frames ``k0 .. k1 - 1`` of a run in the compiled loop (:func:`_run`, which says what it
    does); returns ``(k, status)``."""
    return _run(state.x, state.P, state.nf, data.Z, data.offered, tables.step, tables.Bds, tables.Cs, tables.Ds,
                tables.Qs, tables.dts, grid.Gf, grid.n_rate, grid.omega_ref, grid.rebin_at, grid.grid_step,
                grid.grid_n0, grid.n_grid, grid.band_lo, grid.band_hi, out.ref_out, data.H, data.cols, data.r_var,
                data.gate, out.Hm, out.rcols, out.prior, out.prior_std, out.post, out.post_std, out.states, out.used,
                out.rejected, out.ll, out.nis, out.cov, out.cidx, out.omega_hz, out.omega_std_hz, store.P_post,
                store.stab, store.sDf, tables.tab_base, store.sW, store.sHb, store.sy, store.sm, store.soff, k0, k1,
                *ws.args())

if HAVE_NUMBA:
    from numba import njit

    from estimator.filter.kernel import predict, readout, update

    @njit(cache=True, nogil=True)
    def pack_lower(P, out):  # pragma: no cover - compiled
        """The lower triangle of the symmetric ``P`` packed by rows into ``out``: ``P[i, j]``
        (``j <= i``) at ``i (i + 1) / 2 + j`` (BLAS's column-major upper packing of ``P``)."""
        o = 0
        for i in range(P.shape[0]):
            pi = P[i]
            for j in range(i + 1):
                out[o + j] = pi[j]
            o += i + 1
        return 0

    @njit(cache=True, nogil=True)
    def _store_transition(k, stab, sDf, tab, Dk, nz):  # pragma: no cover - compiled
        """Frame ``k``'s transition for the smoother: its entry ``tab`` of the run's tables and,
        with tracked frequencies, the columns of ``D`` this frame filled (``sDf[k]``)."""
        stab[k] = tab
        for i in range(sDf.shape[1]):
            for c in range(sDf.shape[2]):
                sDf[k, i, c] = Dk[i, nz + c]
        return 0

    @njit(cache=True, nogil=True)
    def _store_update(k, m, sW, sHb, sy, sm, soff, Wt, H, S, y, idx):  # pragma: no cover - compiled
        """Frame ``k``'s update as the smoother needs it, from :func:`estimator.filter.kernel.update`'s
        workspace: ``m`` measurements used (rows ``idx``), ``W^T = L^-1 H P^-`` (``Wt``), the
        whitened innovations ``L^-1 y`` (``y``) and ``Hb = L^-1 H[idx]`` (``S = L L^T``, with
        ``L[a, j]`` at ``S[j, a]``); into rows ``soff[k] ..`` of the stores (each frame has the
        rows of its offered measurements, more than it uses only where some were gated out)."""
        sm[k] = max(m, 0)
        n, nc = Wt.shape[1], H.shape[1]
        o = soff[k]
        for a in range(m):
            wa, ha = Wt[a], sHb[o + a]
            for i in range(n):
                sW[o + a, i] = wa[i]
            sy[o + a] = y[a]
            r = idx[a]
            for c in range(nc):
                ha[c] = H[r, c]
            for j in range(a):                        # forward substitution by L
                l = S[j, a]
                hj = sHb[o + j]
                for c in range(nc):
                    ha[c] -= l * hj[c]
            inv = 1.0 / S[a, a]
            for c in range(nc):
                ha[c] *= inv
        return 0

    @njit(cache=True, nogil=True)
    def _run(x, P, nf, Z, offered, step, Bds, Cs, Ds, Qs, dts, Gf, n_rate, omega_ref, rebin_at, grid_step, grid_n0,
            n_grid, band_lo, band_hi, ref_out, H, cols, r_var, gate,
            Hm, rcols, prior, prior_std, post, post_std, states, used, rejected, ll, nis, cov, cidx, omega_hz,
            omega_std_hz,
            P_post, stab, sDf, tab_base, sW, sHb, sy, sm, soff, k0, k1,
            Dk, U, V, T, Pg, xg, Wt, Hs, Pc, S, y, idx, G, Pcc, iw, dw, ch):  # pragma: no cover - compiled
        """Frames ``k0 .. k1 - 1`` of a run: predict with table entry ``step[k]`` (none where
        ``step[k] < 0``, the first frame), read out the prior, update, read out the posterior,
        record.

        With ``P_post`` and the other stores of F rows (else 0 rows) it also keeps what the
        smoother's backward pass needs (:func:`estimator.filter.kernel_rts.smooth_segment`): each frame's
        posterior covariance (its lower triangle, packed by rows: :func:`pack_lower`), the
        transition into it (``stab[k]``: its entry of the run's tables, this chunk's starting at
        entry ``tab_base``; ``sDf[k]``: the frequency columns of ``D`` it filled) and its update's ``sm``
        measurements, whitened, in rows ``soff[k] ..`` of ``sW``, ``sHb``, ``sy``
        (:func:`_store_update`).

        With tracked fundamentals (``Gf`` of shape (n_freq, nz, nz), ``d Omega / d omega_i``),
        the frequency columns of ``D`` are filled from the posterior before each prediction
        (the extended filter's Jacobian, ``dt G_i D z`` and, with rates, ``dt^2 / 2 G_i D z``),
        and a frequency deviation that passes ``rebin_at`` (the estimator's ``rebin_threshold``)
        moves the reference (:meth:`estimator.MembraneEstimator.rebin`'s rule): here, for one
        tracked fundamental whose new grid point ``grid_step * n`` is one of the ``n_grid`` whose
        tables follow the current reference's (table sets ``1 + n - grid_n0``, each of
        ``len(dts)`` steps: the step ``s`` of set ``g`` is entry ``g * len(dts) + s``) and lies in
        ``band_lo .. band_hi``; otherwise the run returns after that frame so that the caller
        moves it. ``ref_out[k]`` records the reference after frame ``k``.

        Returns ``(k, status)``: frames done up to ``k`` (exclusive); status 0 when ``k1`` was
        reached, 1 for a rebin after frame ``k - 1``, 2 when the innovation covariance lost
        positive definiteness at frame ``k``."""
        keep_cov = cov.shape[0] == Z.shape[0]
        keep_smoother = P_post.shape[0] == Z.shape[0]
        n_freq = Gf.shape[0]
        nz = Gf.shape[1]
        nb = 2 * Bds.shape[2]
        n_base = nb + nz
        n_steps = dts.shape[0]
        base = 0                                      # the table set of the current reference
        for k in range(k0, k1):
            s = step[k]
            if s >= 0:
                s += base
                if n_freq > 0:
                    D0 = Ds[s]
                    for i in range(D0.shape[0]):
                        for j in range(D0.shape[1]):
                            Dk[i, j] = D0[i, j]
                    dt = dts[s - base]
                    for i in range(nz):
                        acc = 0.0
                        for j in range(nz):
                            acc += D0[i, j] * x[nb + j]
                        xg[i] = acc                       # D z
                    for f in range(n_freq):
                        for i in range(nz):
                            acc = 0.0
                            for j in range(nz):
                                acc += Gf[f, i, j] * xg[j]
                            Dk[i, nz + f] = dt * acc
                            if n_rate > 0:
                                Dk[i, nz + n_freq + f] = 0.5 * dt * dt * acc
                    if keep_smoother:
                        _store_transition(k, stab, sDf, tab_base + s, Dk, nz)
                    predict(x, P, nf, Bds[s], Cs[s], Dk, Qs[s], U, V, T, Pg, xg, iw, dw, ch)
                else:
                    if keep_smoother:
                        stab[k] = tab_base + s
                    predict(x, P, nf, Bds[s], Cs[s], Ds[s], Qs[s], U, V, T, Pg, xg, iw, dw, ch)
            readout(x, P, Hm, rcols, prior[k], prior_std[k], G, Pcc, iw, dw, ch)
            m, lk, nk = update(x, P, nf, Z[k], offered[k], H, cols, r_var, gate, used[k], rejected[k], Wt, Hs, Pc,
                               S, y, idx, iw, dw, ch)
            if m < 0:
                return k, 2
            ll[k] = lk
            nis[k] = nk
            if keep_smoother:
                _store_update(k, m, sW, sHb, sy, sm, soff, Wt, H, S, y, idx)
            readout(x, P, Hm, rcols, post[k], post_std[k], G, Pcc, iw, dw, ch)
            for i in range(x.shape[0]):
                states[k, i] = x[i]
            if keep_smoother:
                pack_lower(P, P_post[k])
            if keep_cov:
                for a in range(cov.shape[1]):
                    for b in range(cov.shape[1]):
                        cov[k, a, b] = P[cidx[a], cidx[b]]
            rebin = False
            for f in range(omega_hz.shape[1]):
                if f < n_freq:
                    dev = x[n_base + f]                 # the tracked deviation, rad/s
                    omega_hz[k, f] = (omega_ref[f] + dev) / (2 * math.pi)
                    omega_std_hz[k, f] = math.sqrt(max(P[n_base + f, n_base + f], 0.0)) / (2 * math.pi)
                    if abs(dev) > rebin_at:
                        rebin = True
                else:
                    omega_hz[k, f] = omega_ref[f] / (2 * math.pi)
                    omega_std_hz[k, f] = 0.0
            if rebin:
                moved = False
                if n_freq == 1 and n_grid > 0:
                    target = min(max(omega_ref[0] + x[n_base], band_lo), band_hi)
                    n_new = math.floor(target / grid_step + 0.5)
                    ref = grid_step * n_new
                    if grid_n0 <= n_new < grid_n0 + n_grid and band_lo <= ref <= band_hi:
                        omega_ref[0] = ref
                        x[n_base] = target - ref
                        states[k, n_base] = x[n_base]
                        omega_hz[k, 0] = (ref + x[n_base]) / (2 * math.pi)
                        base = (1 + n_new - grid_n0) * n_steps
                        moved = True
                    elif min(max(ref, band_lo), band_hi) == omega_ref[0]:
                        # at the band's edge already, pushed beyond it: the reference stays (the
                        # rule clamps it to the band), the deviation is clamped; no new tables
                        x[n_base] = target - omega_ref[0]
                        states[k, n_base] = x[n_base]
                        omega_hz[k, 0] = (omega_ref[0] + x[n_base]) / (2 * math.pi)
                        moved = True
                if not moved:
                    ref_out[k, 0] = omega_ref[0]
                    ref_out[k, 1] = omega_ref[1]
                    return k + 1, 1
            ref_out[k, 0] = omega_ref[0]
            ref_out[k, 1] = omega_ref[1]
        return k1, 0
