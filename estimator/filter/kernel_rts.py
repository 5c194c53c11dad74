"""The compiled smoother's backward pass over one segment of a run (:func:`smooth_segment`), from
what the whole-run kernel stored (:func:`estimator.filter.kernel_run.run`); used by
:mod:`estimator.run.smoother`.

It gives the RTS smoother's numbers through the equivalent adjoint recursion, Bierman's
modified Bryson-Frazier smoother (Bierman 1977, *Factorization Methods for Discrete Sequential
Estimation*, ch. X), which needs no inverse of the prior covariance and no Q:

    lambda~_k = Hb^T yb + (I - W Hb)^T lambda^_k,
    Lambda~_k = Hb^T Hb + (I - W Hb)^T Lambda^_k (I - W Hb),
    lambda^_{k-1} = Phi_k^T lambda~_k,      Lambda^_{k-1} = Phi_k^T Lambda~_k Phi_k,
    x^s_k = x_k + P_k lambda^_k,            P^s_k = P_k - P_k Lambda^_k P_k,

from ``lambda^ = 0``, ``Lambda^ = 0`` at the segment's last frame, with the update's whitened
quantities as the kernel has them: ``S = L L^T``, ``Hb = L^-1 H``, ``yb = L^-1 (z - H x^-)``,
``W = P^- Hb^T`` (the gain is ``K = W L^-1``, ``K H = W Hb``). In exact arithmetic
``P^s_{k+1} - P^-_{k+1} = -P^-_{k+1} Lambda~_{k+1} P^-_{k+1}`` and RTS's
``C_k P^-_{k+1} = P_k Phi_{k+1}^T``, so both give the same smoothed means and covariances (the
tests hold this one equal to the numpy RTS smoother and filterpy's ``rts_smoother`` to 1e-9).

Work per frame, paper configuration (``n = 53``, ``nb = 42``, ``ng = 11``, ``m`` about 15, the
read-out on ``nJ = 24`` states): ``Lambda W`` (``n^2 m``), the transition with the block
structure of :mod:`estimator.filter.kernel` (``nb^2 ng``) and the read-out ``P_J Lambda P_J^T``
(``nJ n^2``): about 0.4 Mflop, against about 1.5 for the RTS form (``Phi P``, the solve by
``P^-``, ``C (P^s - P^-) C^T``). The dense products go to BLAS (:mod:`estimator.filter.blas`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from estimator.filter.blas import CH_N, CH_T, gemm

__all__ = ["smooth_segment"]

_FM = {"contract", "reassoc"}


@njit(cache=True, fastmath=_FM)
def _readout(k, states, P_post, lam, Lam, rows, cols, J, cpos, rpos, xs, mean, std, acov, PJ, T1, Ms, Mcc,
             G, ch, iw, dw):  # pragma: no cover - compiled
    """Frame ``k``'s smoothed mean (into ``xs[k]``), the deflection and its standard deviation
    at the points ``rows`` (on state columns ``cols``), and the smoothed covariance of the
    states ``J[rpos]`` when ``acov`` has rows."""
    n = states.shape[1]
    nJ = J.size
    Pk = P_post[k]                                     # the lower triangle, packed by rows
    xk = xs[k]
    for i in range(n):
        xk[i] = states[k, i]
    o = 0
    for i in range(n):                                 # x + P lambda, row i's lower part and its mirror
        li = lam[i]
        s = 0.0
        for j in range(i):
            p = Pk[o + j]
            s += p * lam[j]
            xk[j] += p * li
        xk[i] += s + Pk[o + i] * li
        o += i + 1
    for a in range(nJ):                                # the rows J of P
        pa, r = PJ[a], J[a]
        o = r * (r + 1) // 2
        for i in range(r + 1):
            pa[i] = Pk[o + i]
        for i in range(r + 1, n):
            pa[i] = Pk[i * (i + 1) // 2 + r]
    # T1 = P_J Lambda (nJ x n), Ms = T1 P_J^T (nJ x nJ): P^s_JJ = P_JJ - Ms
    gemm(ch, CH_N, CH_N, n, nJ, n, 1.0, Lam, n, PJ, n, 0.0, T1, n, iw, dw)
    gemm(ch, CH_T, CH_N, nJ, nJ, n, 1.0, PJ, n, T1, n, 0.0, Ms, nJ, iw, dw)
    for a in range(nJ):
        for b in range(a + 1):
            v = PJ[a, J[b]] - 0.5 * (Ms[a, b] + Ms[b, a])
            Ms[a, b] = v
            Ms[b, a] = v
    K, nc = rows.shape
    for c in range(nc):                                  # P^s at the read-out columns
        mc, sc = Mcc[c], Ms[cpos[c]]
        for e in range(nc):
            mc[e] = sc[cpos[e]]
    gemm(ch, CH_N, CH_N, nc, K, nc, 1.0, Mcc, nc, rows, nc, 0.0, G, nc, iw, dw)    # G = rows P^s_cc
    for p in range(K):
        s = 0.0
        v = 0.0
        rp, gp = rows[p], G[p]
        for c in range(nc):
            s += rp[c] * xk[cols[c]]
            v += gp[c] * rp[c]
        mean[k, p] = s
        std[k, p] = math.sqrt(v) if v > 0.0 else 0.0
    if acov.shape[0] > 0:
        for i in range(rpos.size):
            for j in range(rpos.size):
                acov[k, i, j] = Ms[rpos[i], rpos[j]]


@njit(cache=True, fastmath=_FM)
def _through_update(m, Wt, Hb, yb, lam, Lam, cols, At, E, X, G1, HEH, r, ch, iw, dw):  # pragma: no cover
    """``lambda^ -> lambda~`` and ``Lambda^ -> Lambda~`` through one frame's update (``m``
    measurements; ``Wt = W^T``, ``Hb`` on the columns ``cols``, ``yb``), in place."""
    n = lam.size
    nc = cols.size
    # lambda~ = lambda + Hb^T (yb - W^T lambda)
    for j in range(m):
        s = yb[j]
        wj = Wt[j]
        for i in range(n):
            s -= wj[i] * lam[i]
        r[j] = s
    for c in range(nc):
        s = 0.0
        for j in range(m):
            s += Hb[j, c] * r[j]
        lam[cols[c]] += s
    # A = Lambda W (as At = A^T, m x n), E = W^T A + I, X = A Hb (n x nc), HEH = Hb^T E Hb
    gemm(ch, CH_N, CH_N, n, m, n, 1.0, Lam, n, Wt, n, 0.0, At, n, iw, dw)
    gemm(ch, CH_T, CH_N, m, m, n, 1.0, Wt, n, At, n, 0.0, E, E.shape[1], iw, dw)
    for a in range(m):
        for b in range(a):
            v = 0.5 * (E[a, b] + E[b, a])
            E[a, b] = v
            E[b, a] = v
        E[a, a] += 1.0
    gemm(ch, CH_N, CH_T, nc, n, m, 1.0, Hb, nc, At, n, 0.0, X, nc, iw, dw)
    gemm(ch, CH_N, CH_N, nc, m, m, 1.0, Hb, nc, E, E.shape[1], 0.0, G1, nc, iw, dw)
    gemm(ch, CH_N, CH_T, nc, nc, m, 1.0, G1, nc, Hb, nc, 0.0, HEH, nc, iw, dw)
    # Lambda~ = Lambda - X (on the columns cols) - X^T (on the rows cols) + HEH (on cols x cols)
    for i in range(n):
        li, xi = Lam[i], X[i]
        for c in range(nc):
            li[cols[c]] -= xi[c]
    for c in range(nc):
        lc = Lam[cols[c]]
        for i in range(n):
            lc[i] -= X[i, c]
    for c in range(nc):
        lc, hc = Lam[cols[c]], HEH[c]
        for e in range(nc):
            lc[cols[e]] += 0.5 * (hc[e] + HEH[e, c])


@njit(cache=True, fastmath=_FM)
def _through_transition(Bd, C, D, lam, Lam, Y, Z, GG, lg, ch, iw, dw):  # pragma: no cover - compiled
    """``lambda~_k -> lambda^_{k-1} = Phi^T lambda~`` and ``Lambda~ -> Phi^T Lambda~ Phi`` for
    ``Phi = [[B, C], [0, D]]`` (the 2 x 2 mode blocks ``Bd``), in place."""
    ne = Bd.shape[1]
    nb = 2 * ne
    n = lam.size
    ng = n - nb
    b00, b01, b10, b11 = Bd[0], Bd[1], Bd[2], Bd[3]
    # lambda: g part C^T lambda_b + D^T lambda_g, then b part B^T lambda_b
    for j in range(ng):
        s = 0.0
        for i in range(nb):
            s += C[i, j] * lam[i]
        for i in range(ng):
            s += D[i, j] * lam[nb + i]
        lg[j] = s
    for j in range(ng):
        lam[nb + j] = lg[j]
    for i in range(ne):
        a, v = lam[i], lam[ne + i]
        lam[i] = b00[i] * a + b10[i] * v
        lam[ne + i] = b01[i] * a + b11[i] * v
    if ng > 0:
        # Y = L_bb C + L_bg D (nb x ng), Z = L_gb C + L_gg D (ng x ng), GG = C^T Y + D^T Z
        gemm(ch, CH_N, CH_N, ng, nb, nb, 1.0, C, ng, Lam, n, 0.0, Y, ng, iw, dw)
        gemm(ch, CH_N, CH_N, ng, nb, ng, 1.0, D, ng, Lam[:, nb:], n, 1.0, Y, ng, iw, dw)
        gemm(ch, CH_N, CH_N, ng, ng, nb, 1.0, C, ng, Lam[nb:], n, 0.0, Z, ng, iw, dw)
        gemm(ch, CH_N, CH_N, ng, ng, ng, 1.0, D, ng, Lam[nb:, nb:], n, 1.0, Z, ng, iw, dw)
        gemm(ch, CH_N, CH_T, ng, ng, nb, 1.0, Y, ng, C, ng, 0.0, GG, ng, iw, dw)
        gemm(ch, CH_N, CH_T, ng, ng, ng, 1.0, Z, ng, D, ng, 1.0, GG, ng, iw, dw)
        for i in range(ng):
            for j in range(i + 1):
                v = 0.5 * (GG[i, j] + GG[j, i])
                Lam[nb + i, nb + j] = v
                Lam[nb + j, nb + i] = v
        # L_bg = B^T Y (and L_gb its transpose)
        for i in range(ne):
            c00, c01, c10, c11 = b00[i], b01[i], b10[i], b11[i]
            ya, yv = Y[i], Y[ne + i]
            for j in range(ng):
                a, v = ya[j], yv[j]
                u0 = c00 * a + c10 * v
                u1 = c01 * a + c11 * v
                Lam[i, nb + j] = u0
                Lam[nb + j, i] = u0
                Lam[ne + i, nb + j] = u1
                Lam[nb + j, ne + i] = u1
    # L_bb <- B^T L_bb B, block by block: entry (i, j) of each output block needs only entry
    # (i, j) of each input block
    for i in range(ne):
        c00, c01, c10, c11 = b00[i], b01[i], b10[i], b11[i]
        for j in range(i + 1):
            aa, av, va, vv = Lam[i, j], Lam[i, ne + j], Lam[ne + i, j], Lam[ne + i, ne + j]
            r00 = aa * b00[j] + av * b10[j]
            r01 = aa * b01[j] + av * b11[j]
            r10 = va * b00[j] + vv * b10[j]
            r11 = va * b01[j] + vv * b11[j]
            o00 = c00 * r00 + c10 * r10
            o01 = c00 * r01 + c10 * r11
            o10 = c01 * r00 + c11 * r10
            o11 = c01 * r01 + c11 * r11
            Lam[i, j] = o00
            Lam[j, i] = o00
            Lam[i, ne + j] = o01
            Lam[ne + j, i] = o01
            Lam[ne + i, j] = o10
            Lam[j, ne + i] = o10
            Lam[ne + i, ne + j] = o11
            Lam[ne + j, ne + i] = o11


@njit(cache=True)
def smooth_segment(states, P_post, tBd, tC, tD, stab, sDf, sW, sHb, sy, sm, soff, a, b, rows, cols, J, cpos, rpos,
                   xs, mean, std, acov, ch):  # pragma: no cover - compiled
    """The backward pass over frames ``a .. b - 1`` (one segment: no restart inside), in
    place: smoothed means into ``xs[a:b]``, the smoothed deflection and its standard deviation
    at the points ``rows`` (read on state columns ``cols``) into ``mean``, ``std``, and, when
    ``acov`` has rows, the smoothed covariance of the states ``J[rpos]``.

    Per frame ``k`` the forward run stored the posterior ``P_post[k]`` (its lower triangle packed
    by rows, :func:`estimator.filter.kernel_run.pack_lower`), the transition into the frame as its
    entry ``q = stab[k]`` of the run's tables, blocks ``tBd[q]``, ``tC[q]``, ``tD[q]``, with the
    frequency columns of ``D`` the frame filled (``sDf[k]``), and the update's ``sm[k]``
    measurements from row ``o = soff[k]`` on: ``sW[o : o + m] = W^T`` (m x n), ``sHb[o : o + m]``
    (m x ``cols.size``) and ``sy[o : o + m]``. ``J`` are the states read out (``cols`` is
    ``J[cpos]``)."""
    n = states.shape[1]
    nc = cols.size
    m_all = 1
    for k in range(a, b):
        m_all = max(m_all, sm[k])
    nJ = J.size
    nb = 2 * tBd.shape[2]
    nz, nfc = sDf.shape[1], sDf.shape[2]
    ng = max(n - nb, 1)
    lam = np.zeros(n)
    Lam = np.zeros((n, n))
    PJ, T1, Ms = np.empty((nJ, n)), np.empty((nJ, n)), np.empty((nJ, nJ))
    At, E, X = np.empty((m_all, n)), np.empty((m_all, m_all)), np.empty((n, nc))
    G1, HEH, r = np.empty((m_all, nc)), np.empty((nc, nc)), np.empty(m_all)
    Y, Z, GG, lg = np.empty((nb, ng)), np.empty((ng, ng)), np.empty((ng, ng)), np.empty(ng)
    Mcc, G = np.empty((nc, nc)), np.empty((rows.shape[0], nc))
    Dk = np.empty((ng, ng))
    iw = np.empty(8, np.int32)
    dw = np.empty(4)
    k = b - 1
    while True:
        _readout(k, states, P_post, lam, Lam, rows, cols, J, cpos, rpos, xs, mean, std, acov, PJ, T1, Ms, Mcc,
                 G, ch, iw, dw)
        if k == a:
            break
        m = sm[k]
        if m > 0:
            o = soff[k]
            _through_update(m, sW[o : o + m], sHb[o : o + m], sy[o : o + m], lam, Lam, cols, At, E, X, G1, HEH, r,
                            ch, iw, dw)
        q = stab[k]
        D = tD[q]
        if nfc > 0:                                  # the frequency columns this frame filled
            for i in range(D.shape[0]):
                for j in range(D.shape[1]):
                    Dk[i, j] = D[i, j]
            for i in range(nz):
                for c in range(nfc):
                    Dk[i, nz + c] = sDf[k, i, c]
            D = Dk
        _through_transition(tBd[q], tC[q], D, lam, Lam, Y, Z, GG, lg, ch, iw, dw)
        k -= 1
    return 0
