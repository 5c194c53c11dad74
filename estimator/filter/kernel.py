"""The compiled filter kernel: predict and update that exploit the model's structure.

The state is ``x = (beta, g)``: ``beta = (alpha, alpha')`` of the ``N_EF`` modes
(``nb = 2 N_EF``) and ``ng`` further states ``g`` (the excitation oscillators ``z``, and
the residual-frame states when present). The transition has the block form

    Phi = [[B, C],      B: one 2 x 2 block per mode, on (alpha_i, alpha'_i) (the modes of
           [0, D]]         Eq. (14) are decoupled, see :mod:`estimator.model.modes`);
                        C: nb x ng, the modes driven by the oscillators; D: ng x ng,

and the measurement ``H`` acts on a few columns only (``alpha``, and the frame states):
``y = H x[cols] + v``, ``R = r I``. The kernel works in place on ``x`` and ``P`` with scratch
arrays allocated once (:class:`Workspace`) and uses the symmetric form ``P+ = P- - W W^T``,
``W = P- H^T L^-T`` (``S = L L^T``): with exact arithmetic the Joseph form of
:mod:`estimator.filter.kalman` (the gain is optimal); in floating point they agree to round-off
(the tests keep both equal to 1e-9, and equal to filterpy's ``KalmanFilter``). Every
symmetric result is computed on one triangle and mirrored, so ``P`` stays exactly symmetric.

The 2 x 2 mode blocks and the triangular solve by ``L`` are compiled loops; the dense products
go to BLAS and LAPACK (scipy's ``dgemm``, ``dsyrk``, ``dgemv``, ``dpotrf``, bound in
:mod:`estimator.filter.blas`), called from the compiled code without the interpreter and without
allocation. The block layout of the transition is :mod:`estimator.model.blocks`; the smoother's
backward pass over what the whole-run loop (:func:`estimator.filter.kernel_run.run`) stores is
:mod:`estimator.filter.kernel_rts`.

Floating-point work per frame, paper configuration (``N_EF = 21``, ``nb = 42``, ``ng = 11``,
``n = 53``, ``m`` measurements used, about 15; a multiply-add counts as 2 flops):

======================================  ===============================  ==========
step                                    operation                        flops
======================================  ===============================  ==========
predict: ``B P_bb B^T``                 2 x 2 blocks, rows then columns  14 k
predict: ``C P_gg``, ``B P_bg``, D      dgemm and loops                  14 k
predict: ``V C^T + C V^T``              dgemm, then mirrored             39 k
update: ``P H^T``                       dgemm ``n x m x N_EF``           33 k
update: ``S``, ``L``, ``L^-1``          loops, dpotrf, loops             17 k
update: ``P - W W^T``                   dsyrk, lower triangle            43 k
read-out: prior mean and std at 40      dgemm and dots                   36 k
======================================  ===============================  ==========

about 200 k flops a frame (``benchmarks/estimator_speed.py`` prints the rate reached).
Compiled with numba, ``cache=True``: once per machine, on disk beside this file. Without
numba (:data:`HAVE_NUMBA` False) the estimator uses the numpy path of :mod:`estimator.filter.kalman`.
"""

from __future__ import annotations

import math

import numpy as np

from estimator.filter.kalman import GATE_MIN_OFFERED

try:
    from numba import njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without numba
    HAVE_NUMBA = False

if HAVE_NUMBA:
    from estimator.filter.blas import CH_L, CH_N, CH_T, gemm, gemv, potrf, syrk

__all__ = ["HAVE_NUMBA", "Workspace", "predict", "predict_from", "update", "readout", "step", "LOG_2PI"]

LOG_2PI = math.log(2 * math.pi)
_FM = {"contract", "reassoc"}  # fused multiply-adds and vectorised sums; NaN and inf keep their meaning


class Workspace:
    """Scratch arrays of one filter, allocated once (no allocation per frame).

    ``n`` states, ``nb`` modal states, up to ``m_all`` measurements on ``n_cols`` columns,
    ``n_out`` read-out points.
    """

    def __init__(self, n: int, nb: int, m_all: int, n_cols: int, n_out: int = 1):
        ng = max(n - nb, 0)
        self.U = np.empty((nb, max(ng, 1)))
        self.V = np.empty((nb, max(ng, 1)))
        self.T = np.empty((nb, nb))
        self.Pg = np.empty((max(ng, 1), max(ng, 1)))
        self.xg = np.empty(max(ng, 1))
        self.Dk = np.empty((max(ng, 1), max(ng, 1)))
        self.Wt = np.empty((max(m_all, 1), n))
        self.Hs = np.empty((max(m_all, 1), n_cols))
        self.Pc = np.empty((n_cols, n))
        self.S = np.empty((max(m_all, 1), max(m_all, 1)))
        self.y = np.empty(max(m_all, 1))
        self.idx = np.empty(max(m_all, 1), np.int64)
        self.G = np.empty((max(n_out, 1), n_cols))
        self.Pcc = np.empty((n_cols, n_cols))
        self.iw = np.empty(8, np.int32)
        self.dw = np.empty(4)
        self.ch = np.frombuffer(b"NTLUR", np.uint8).copy()   # the BLAS characters, by index
        self.offered = np.empty(max(m_all, 1), np.bool_)

    def args(self):
        """The scratch arrays in the order :func:`run` takes them (from ``Dk`` on)."""
        return (self.Dk, self.U, self.V, self.T, self.Pg, self.xg, self.Wt, self.Hs, self.Pc, self.S, self.y,
                self.idx, self.G, self.Pcc, self.iw, self.dw, self.ch)


if HAVE_NUMBA:
    @njit(cache=True, fastmath=_FM, nogil=True)
    def predict(x, P, nf, Bd, C, D, Q, U, V, T, Pg, xg, iw, dw, ch):  # pragma: no cover - compiled
        """In place: ``x = Phi x`` and ``P = Phi P Phi^T + Q`` on the leading ``nf`` states
        (``nf = nb``: the states ``g`` are a known input, the setpoint method)."""
        return predict_from(x, P, x, P, nf, Bd, C, D, Q, U, V, T, Pg, xg, iw, dw, ch)

    @njit(cache=True, fastmath=_FM, nogil=True)
    def predict_from(x0, P0, x, P, nf, Bd, C, D, Q, U, V, T, Pg, xg, iw, dw, ch):  # pragma: no cover - compiled
        """:func:`predict` of ``(x0, P0)`` into ``(x, P)``, without copying them first (they may be
        the same arrays): every entry of ``P0`` is read before the entry of ``P`` it gives is written."""
        ne = Bd.shape[1]
        nb = 2 * ne
        n = x.shape[0]
        ng = n - nb
        ldp = P.shape[1]
        b00, b01, b10, b11 = Bd[0], Bd[1], Bd[2], Bd[3]
        # the mean: beta = B beta + C g, g = D g
        for j in range(ng):
            xg[j] = x0[nb + j]
        for i in range(ne):
            a, v = x0[i], x0[ne + i]
            x[i] = b00[i] * a + b01[i] * v
            x[ne + i] = b10[i] * a + b11[i] * v
        for i in range(nb):
            s = 0.0
            for j in range(ng):
                s += C[i, j] * xg[j]
            x[i] += s
        for i in range(ng):
            s = 0.0
            for j in range(ng):
                s += D[i, j] * xg[j]
            x[nb + i] = s
        # P_bb <- B P_bb B^T, elementwise (so in place when P0 is P): with B = [[b00, b01], [b10, b11]]
        # (diagonal blocks), entry (i, j) of each output block needs only entry (i, j) of each input block
        for i in range(ne):
            c00, c01, c10, c11 = b00[i], b01[i], b10[i], b11[i]
            saa, sav, sva, svv = P0[i], P0[i, ne:], P0[ne + i], P0[ne + i, ne:]
            paa, pav, pva, pvv = P[i], P[i, ne:], P[ne + i], P[ne + i, ne:]
            for j in range(ne):
                aa, av, va, vv = saa[j], sav[j], sva[j], svv[j]
                ra = b00[j] * aa + b01[j] * av        # row i of (P B^T), alpha part
                rv = b10[j] * aa + b11[j] * av
                sa = b00[j] * va + b01[j] * vv
                sv = b10[j] * va + b11[j] * vv
                paa[j] = c00 * ra + c01 * sa
                pav[j] = c00 * rv + c01 * sv
                pva[j] = c10 * ra + c11 * sa
                pvv[j] = c10 * rv + c11 * sv
        if nf > nb:
            # U = B P_bg; V = C P_gg (dgemm: column-major V^T = P_gg C^T)
            for i in range(ne):
                c00, c01, c10, c11 = b00[i], b01[i], b10[i], b11[i]
                pa, pv, ua, uv = P0[i, nb:], P0[ne + i, nb:], U[i], U[ne + i]
                for j in range(ng):
                    a, v = pa[j], pv[j]
                    ua[j] = c00 * a + c01 * v
                    uv[j] = c10 * a + c11 * v
            gemm(ch, CH_N, CH_N, ng, nb, ng, 1.0, P0[nb:, nb:], P0.shape[1], C, ng, 0.0, V, ng, iw, dw)
            for i in range(nb):
                ui, vi = U[i], V[i]
                for j in range(ng):
                    cp = vi[j]
                    vi[j] = ui[j] + 0.5 * cp            # V = U + C P_gg / 2, for P_bb
                    ui[j] += cp                         # U + C P_gg, for P_bg
            # P_bg = (U + C P_gg) D^T: column-major P_bg^T (ng x nb) = D (U + C P_gg)^T
            gemm(ch, CH_T, CH_N, ng, nb, ng, 1.0, D, ng, U, ng, 0.0, P[:, nb:], ldp, iw, dw)
            # P_gg <- D P_gg D^T: Pg = D P_gg, then P_gg = Pg D^T
            gemm(ch, CH_N, CH_N, ng, ng, ng, 1.0, P0[nb:, nb:], P0.shape[1], D, ng, 0.0, Pg, ng, iw, dw)
            gemm(ch, CH_T, CH_N, ng, ng, ng, 1.0, D, ng, Pg, ng, 0.0, P[nb:, nb:], ldp, iw, dw)
            # T = C V^T by dgemm (column-major T^T = V C^T)
            gemm(ch, CH_T, CH_N, nb, nb, ng, 1.0, V, ng, C, ng, 0.0, T, nb, iw, dw)
            # P_bb += T + T^T + Q (= V C^T + C V^T + Q), lower, mirrored; P_gb = P_bg^T + Q; P_gg + Q
            for i in range(nb):
                pi, ti, qi = P[i], T[i], Q[i]
                for j in range(i + 1):
                    v = pi[j] + ti[j] + T[j, i] + qi[j]
                    pi[j] = v
                    P[j, i] = v
            for i in range(nb, n):
                pi, qi = P[i], Q[i]
                for j in range(nb):
                    v = P[j, i] + qi[j]
                    pi[j] = v
                    P[j, i] = v
                for j in range(nb, i + 1):
                    v = pi[j] + qi[j]
                    pi[j] = v
                    P[j, i] = v
        else:
            # + Q on the lower triangle (row-major), mirrored
            for i in range(nf):
                pi, qi = P[i], Q[i]
                for j in range(i + 1):
                    v = pi[j] + qi[j]
                    pi[j] = v
                    P[j, i] = v
        return 0

    @njit(cache=True, fastmath=_FM, nogil=True)
    def update(x, P, nf, z, offered, H, cols, r_var, gate, used, rejected, Wt, Hs, Pc, S, y, idx, iw, dw, ch):  # pragma: no cover
        """In place: the filter step with the offered measurements ``z[offered]``, ``y = H x[cols]``.

        A measurement whose normalised innovation squared exceeds ``gate`` (when > 0) is
        rejected, unless more than half of at least ``GATE_MIN_OFFERED`` would be (the
        majority rule of :func:`estimator.filter.kalman.update`). Fills ``used`` and ``rejected``; returns ``(m, log_likelihood, nis)`` with
        ``nis = y^T S^-1 y``: ``(0, 0, nan)`` when nothing was used, ``m = -1`` when ``S`` is
        not positive definite.
        """
        m_all, nc = H.shape
        ldp, ldw, ldc = P.shape[1], Wt.shape[1], Pc.shape[1]
        m = 0
        for r in range(m_all):
            used[r] = False
            rejected[r] = False
            if offered[r]:
                idx[m] = r
                m += 1
        if m == 0:
            return 0, 0.0, np.nan
        for k in range(m):                              # the offered rows of H, and the innovations
            r = idx[k]
            s = z[r]
            for c in range(nc):
                h = H[r, c]
                Hs[k, c] = h
                s -= h * x[cols[c]]
            y[k] = s
        for c in range(nc):                             # the rows of P that H acts on
            pc, pr = Pc[c], P[cols[c]]
            for i in range(nf):
                pc[i] = pr[i]
        # Wt (m x nf, row-major) = H P^T = (P H^T)^T: column-major W (nf x m) = Pc^T Hs^T
        gemm(ch, CH_N, CH_N, nf, m, nc, 1.0, Pc, ldc, Hs, Hs.shape[1], 0.0, Wt, ldw, iw, dw)
        if gate > 0.0:  # chi-square gate on each measurement's own innovation variance
            n_bad = 0
            for k in range(m):
                s = r_var
                for c in range(nc):
                    s += Hs[k, c] * Wt[k, cols[c]]
                if not s > 0.0:
                    return -1, 0.0, np.nan              # not positive definite
                if y[k] * y[k] > gate * s:
                    rejected[idx[k]] = True
                    n_bad += 1
            if 2 * n_bad > m and m >= GATE_MIN_OFFERED:  # the majority disagrees: the prediction is wrong
                for k in range(m):
                    rejected[idx[k]] = False
            keep = 0
            for k in range(m):
                if not rejected[idx[k]]:
                    if keep != k:
                        idx[keep] = idx[k]
                        y[keep] = y[k]
                        for c in range(nc):
                            Hs[keep, c] = Hs[k, c]
                        for i in range(nf):
                            Wt[keep, i] = Wt[k, i]
                    keep += 1
            m = keep
            if m == 0:
                return 0, 0.0, np.nan
        # S = H P H^T + R (m x m; symmetric, so the layout does not matter): S = Hs (W[cols])
        for k in range(m):
            hk, wk = Hs[k], Wt[k]
            for c in range(nc):
                hk[c] = wk[cols[c]]                     # (H P)[:, cols], reusing Hs's rows ...
        for a in range(m):
            r = idx[a]
            for b in range(a + 1):
                s = 0.0
                hb = Hs[b]
                for c in range(nc):
                    s += H[r, c] * hb[c]
                S[b, a] = s                             # ... column-major lower (row-major [b, a], b <= a)
            S[a, a] += r_var
        ms = S.shape[1]
        if potrf(ch, CH_L, m, S, ms, iw) != 0:
            return -1, 0.0, np.nan
        # W^T := L^-1 W^T (rows of Wt, forward substitution; L[a, k] is row-major S[k, a]) and y := L^-1 y
        logdet = 0.0
        for a in range(m):
            wa = Wt[a]
            for k in range(a):
                l = S[k, a]
                wk = Wt[k]
                for i in range(nf):
                    wa[i] -= l * wk[i]
                y[a] -= l * y[k]
            d = S[a, a]
            inv = 1.0 / d
            for i in range(nf):
                wa[i] *= inv
            y[a] *= inv
            logdet += math.log(d)
        nis = 0.0
        for a in range(m):
            nis += y[a] * y[a]
        # x += W y; P -= W W^T (column-major lower = row-major upper, mirrored)
        gemv(ch, CH_N, nf, m, 1.0, Wt, ldw, y, 1.0, x, iw, dw)
        syrk(ch, CH_L, CH_N, nf, m, -1.0, Wt, ldw, 1.0, P, ldp, iw, dw)
        for i in range(nf):
            for j in range(i + 1, nf):
                P[j, i] = P[i, j]
        for k in range(m):
            used[idx[k]] = True
        return m, -0.5 * (nis + 2.0 * logdet + m * LOG_2PI), nis

    @njit(cache=True, nogil=True)
    def offered_measurements(z, mask, offered):  # pragma: no cover - compiled
        """``offered = mask & ~isnan(z)`` in place; returns the offered NaN count, or -1 when an
        offered measurement is infinite."""
        n_nan = 0
        for r in range(z.shape[0]):
            v = z[r]
            if mask[r] and math.isinf(v):
                return -1
            nan = math.isnan(v)
            n_nan += mask[r] and nan
            offered[r] = mask[r] and not nan
        return n_nan

    @njit(cache=True, fastmath=_FM, nogil=True)
    def readout_mean(x, Hm, cols, mean):  # pragma: no cover - compiled
        """Deflection mean ``Hm x[cols]`` at the points (rows of ``Hm``), into ``mean``."""
        K, nc = Hm.shape
        for k in range(K):
            s = 0.0
            for c in range(nc):
                s += Hm[k, c] * x[cols[c]]
            mean[k] = s
        return 0

    @njit(cache=True, fastmath=_FM, nogil=True)
    def readout(x, P, Hm, cols, mean, std, G, Pcc, iw, dw, ch):  # pragma: no cover - compiled
        """Deflection mean ``Hm x[cols]`` and its standard deviation at the points (rows of ``Hm``)."""
        K, nc = Hm.shape
        readout_mean(x, Hm, cols, mean)
        c0 = cols[0]
        if cols[nc - 1] - c0 == nc - 1:                 # contiguous columns: P's block in place
            gemm(ch, CH_N, CH_N, nc, K, nc, 1.0, P[c0:, c0:], P.shape[1], Hm, nc, 0.0, G, nc, iw, dw)
        else:
            for a in range(nc):
                pa = P[cols[a]]
                for b in range(nc):
                    Pcc[a, b] = pa[cols[b]]
            gemm(ch, CH_N, CH_N, nc, K, nc, 1.0, Pcc, nc, Hm, nc, 0.0, G, nc, iw, dw)
        for k in range(K):
            v = 0.0
            for c in range(nc):
                v += G[k, c] * Hm[k, c]
            std[k] = math.sqrt(v) if v > 0.0 else 0.0
        return 0

    @njit(cache=True, fastmath=_FM, nogil=True)
    def step(x0, P0, x, P, Bd, C, D, Q, z, mask, mean, nf, Hm, H, cols, r_var, gate, used, rejected,
             offered, U, V, T, Pg, xg, Wt, Hs, Pc, S, y, idx, iw, dw, ch):  # pragma: no cover - compiled
        """One frame of the per-frame API in one call: the prior ``(x, P)`` of ``(x0, P0)``
        (:func:`predict`), its mean at the read-out rows ``Hm`` (``mean``), then :func:`update`
        in place with the measurements ``z`` that ``mask`` offers and that are not NaN.

        Returns ``(m, log_likelihood, nis, n_nan)`` as :func:`update` does, with ``n_nan`` the
        offered NaN measurements; ``m = -2`` (nothing done) when an offered measurement is
        infinite."""
        n_nan = offered_measurements(z, mask, offered)
        if n_nan < 0:
            return -2, 0.0, np.nan, 0
        predict_from(x0, P0, x, P, nf, Bd, C, D, Q, U, V, T, Pg, xg, iw, dw, ch)
        readout_mean(x, Hm, cols, mean)
        m, ll, nis = update(x, P, nf, z, offered, H, cols, r_var, gate, used, rejected, Wt, Hs, Pc, S, y, idx,
                            iw, dw, ch)
        return m, ll, nis, n_nan
