"""The compiled RTS backward pass over one segment of a run (:func:`rts_segment`), from what the
whole-run kernel stored (:func:`estimator.kernel_run.run`); used by :mod:`estimator.smoother`."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["rts_segment"]


@njit(cache=True)
def rts_segment(states, P_post, x_pri, P_pri, Phis, a, b, rows, cols, ri, xs, mean, std,
                acov):  # pragma: no cover - compiled
    """The RTS backward pass over frames ``a .. b - 1`` (one segment: no restart inside), in
    place: smoothed means into ``xs[a:b]``, the smoothed deflection and its standard deviation
    at the points ``rows`` (read on state columns ``cols``) into ``mean``, ``std``, and, when
    ``acov`` has rows, the smoothed covariance of the states ``ri``. The same recursion as
    :func:`estimator.smoother.rts_backward`, with ``C_k`` from a solve (not an inverse).
    Returns 0, or the frame at which ``P^-_{k+1}`` was not positive definite (then nothing
    before it is written)."""
    n = states.shape[1]
    K, nc = rows.shape
    keep_acov = acov.shape[0] > 0
    Ps = P_post[b - 1].copy()
    for i in range(n):
        xs[b - 1, i] = states[b - 1, i]
    k = b - 1
    while True:
        # read-out of frame k
        for p in range(K):
            s = 0.0
            for c in range(nc):
                s += rows[p, c] * xs[k, cols[c]]
            mean[k, p] = s
            v = 0.0
            for c in range(nc):
                acc = 0.0
                for e in range(nc):
                    acc += Ps[cols[c], cols[e]] * rows[p, e]
                v += rows[p, c] * acc
            std[k, p] = math.sqrt(v) if v > 0.0 else 0.0
        if keep_acov:
            for i in range(ri.size):
                for j in range(ri.size):
                    acov[k, i, j] = Ps[ri[i], ri[j]]
        if k == a:
            break
        k -= 1
        A = Phis[k + 1] @ P_post[k]                 # Phi P_k = (P_k Phi^T)^T
        Pp = 0.5 * (P_pri[k + 1] + P_pri[k + 1].T)
        for i in range(n):                          # a positive diagonal, or not positive definite
            if not Pp[i, i] > 0.0:
                return k + 1
        Ct = np.linalg.solve(Pp, A)                 # C^T = Pp^-1 Phi P_k
        d = xs[k + 1] - x_pri[k + 1]
        xk = states[k] + Ct.T @ d
        for i in range(n):
            xs[k, i] = xk[i]
        Ps = P_post[k] + Ct.T @ (Ps - Pp) @ Ct
        Ps = 0.5 * (Ps + Ps.T)
    return 0
