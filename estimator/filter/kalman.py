"""Linear Kalman filter steps (Section III-B), written for this model's structure.

The measurement matrix of the membrane model only touches the leading ``n_lead`` states
(the modal amplitudes ``alpha``): ``H = [H_lead, 0]``. The update exploits that, and
applies the Joseph form

    P+ = (I - K H) P (I - K H)^T + K R K^T

in factored order (``L P = P - K (P H^T)^T``, then ``P+ = L P + (K R - L P H^T) K^T``),
which is the same expression without forming the n x n matrix ``I - K H``. Joseph form
keeps ``P`` symmetric positive semi-definite for any gain, where ``P - K H P`` can lose
it to round-off (Bucy and Joseph 1968; Simon, *Optimal State Estimation*, Eq. 5.19).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import blas, lapack
from scipy.special import chdtri

__all__ = ["Innovation", "predict", "update", "gate_threshold", "NOT_POSITIVE_DEFINITE", "GATE_MIN_OFFERED"]

#: The gate's majority rule applies from this many offered measurements (see :func:`update`).
GATE_MIN_OFFERED = 4

_LOG_2PI = float(np.log(2 * np.pi))
NOT_POSITIVE_DEFINITE = ("innovation covariance S is not positive definite: a numerical breakdown, typically "
                         "sigma_v_mm far too small or sigma_w / sigma_theta far too large for the data")


@dataclass(frozen=True, eq=False)
class Innovation:
    """Diagnostics of one update.

    Attributes
    ----------
    used : ndarray of bool, shape (m_all,)
        Which of the offered measurements entered the update.
    rejected : ndarray of bool, shape (m_all,)
        Which were offered but rejected by the chi-square gate.
    y : ndarray of shape (m,)
        Innovation of the used measurements, ``z - H x-``.
    S : ndarray of shape (m, m)
        Its covariance ``H P- H^T + R``.
    log_likelihood : float
        ``log N(y; 0, S)`` (0 when nothing was used).
    nis : float
        Normalised innovation squared ``y^T S^-1 y`` (NaN when nothing was used).
    """

    used: np.ndarray
    rejected: np.ndarray
    y: np.ndarray
    S: np.ndarray
    log_likelihood: float
    nis: float = float("nan")


def gate_threshold(probability: float) -> float:
    """The ``probability`` quantile of chi2 with one degree of freedom."""
    return float(chdtri(1, 1.0 - probability))   # scipy.special: no scipy.stats import (1 s)


def predict(x: np.ndarray, P: np.ndarray, Phi: np.ndarray, Q: np.ndarray, *, out: np.ndarray | None = None):
    """Prediction step. ``P`` may cover only the leading ``len(P)`` states of ``x``.

    x- = Phi x;   P- = Phi_f P Phi_f^T + Q_f   (``_f``: the leading block of size len(P))

    ``out``, a scratch array of P's shape, avoids one allocation in hot loops.
    """
    nf = P.shape[0]
    x_pred = Phi @ x                                   # x- = Phi x
    Pf = Phi[:nf, :nf]
    tmp = np.matmul(Pf, P, out=out)
    P_pred = tmp @ Pf.T                                # P- = Phi P Phi^T ...
    P_pred += Q[:nf, :nf]                              # ... + Q
    return x_pred, P_pred


def update(
    x: np.ndarray,
    P: np.ndarray,
    z: np.ndarray,
    H: np.ndarray,
    r_var: float,
    *,
    offered: np.ndarray | None = None,
    gate: float | None = None,
) -> tuple[np.ndarray, np.ndarray, Innovation]:
    """Filter step with a subset of measurements.

    Parameters
    ----------
    x : ndarray of shape (n,)
        Prior mean. Only its leading ``len(P)`` entries are updated.
    P : ndarray of shape (nf, nf)
        Prior covariance of the leading ``nf`` states.
    z : ndarray of shape (m_all,)
        Measurements; only those with ``offered`` true are used.
    H : ndarray of shape (m_all, n_lead)
        Rows of the measurement matrix acting on ``x[:n_lead]`` (zero elsewhere).
    r_var : float
        Measurement noise variance (``R = r_var I``).
    offered : ndarray of bool, shape (m_all,), optional
        Available measurements (default: all).
    gate : float, optional
        Reject a measurement whose ``y_i^2 / S_ii`` exceeds this (see :func:`gate_threshold`),
        unless more than half of the offered ones (and at least :data:`GATE_MIN_OFFERED`)
        would be: then the prediction, not the measurements, is what is wrong (a wrong
        frequency, a state after a long occlusion), and rejecting them would lock the filter
        out of the data. The frame is used whole; the health monitor sees its innovations.

    Returns
    -------
    x+, P+, Innovation
    """
    m_all, n_lead = H.shape
    offered = np.ones(m_all, bool) if offered is None else np.asarray(offered, bool)
    rejected = np.zeros(m_all, bool)
    idx = offered.nonzero()[0]
    if idx.size and gate is not None:
        Hv = H[idx]
        s_diag = np.einsum("ij,ij->i", Hv @ P[:n_lead, :n_lead], Hv) + r_var
        y = z[idx] - Hv @ x[:n_lead]
        if not np.all(s_diag > 0):
            raise np.linalg.LinAlgError(f"{NOT_POSITIVE_DEFINITE} (an innovation variance <= 0)")
        bad = y * y > gate * s_diag                    # normalised innovation squared, chi2(1)
        if 2 * bad.sum() > idx.size and idx.size >= GATE_MIN_OFFERED:
            bad[:] = False                             # the majority disagrees with the prediction
        if bad.any():
            rejected[idx[bad]] = True
            idx = idx[~bad]
    used = np.zeros(m_all, bool)
    used[idx] = True
    m = idx.size
    if m == 0:
        return x, P, Innovation(used, rejected, np.zeros(0), np.zeros((0, 0)), 0.0)

    Hv = H[idx]
    PHt = P[:, :n_lead] @ Hv.T                         # P H^T           (nf, m)
    S = Hv @ PHt[:n_lead]                              # S = H P H^T + R (m, m)
    S.ravel()[:: m + 1] += r_var
    y = z[idx] - Hv @ x[:n_lead]                       # y = z - H x-
    L, info = lapack.dpotrf(S, lower=1, clean=1)       # S = L L^T
    if info != 0:
        raise np.linalg.LinAlgError(f"{NOT_POSITIVE_DEFINITE} (dpotrf info={info})")
    W = blas.dtrsm(1.0, L, PHt, side=1, lower=1, trans_a=1)   # W = P H^T L^-T
    K = blas.dtrsm(1.0, L, W, side=1, lower=1)                # K = W L^-1 = P H^T S^-1
    yw = blas.dtrsv(L, y, lower=1)                            # L^-1 y
    nf = P.shape[0]
    x_post = x.copy()
    x_post[:nf] += W @ yw                              # x+ = x- + K y
    # Joseph form, factored: (I - K H) P = P - K (P H^T)^T, then
    # P+ = (I - K H) P (I - K H)^T + K R K^T = LP + (r K - LP H^T) K^T
    LP = blas.dgemm(-1.0, K, PHt, beta=1.0, c=P, trans_b=1)
    Mj = r_var * K
    Mj -= LP[:, :n_lead] @ Hv.T
    P_post = blas.dgemm(1.0, Mj, K, beta=1.0, c=LP, trans_b=1, overwrite_c=1)
    # Symmetrise: the factored product is symmetric only up to round-off, and without this
    # the antisymmetric part grows over a long run (undamped oscillator states) until S
    # loses positive definiteness.
    P_post += P_post.T
    P_post *= 0.5
    nis = float(yw @ yw)
    ll = -0.5 * (nis + 2.0 * float(np.log(L.diagonal()).sum()) + m * _LOG_2PI)
    return x_post, P_post, Innovation(used, rejected, y, S, ll, nis)
