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
from scipy.linalg import lapack
from scipy.stats import chi2

__all__ = ["Innovation", "predict", "update", "gate_threshold"]

_LOG_2PI = float(np.log(2 * np.pi))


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
    """

    used: np.ndarray
    rejected: np.ndarray
    y: np.ndarray
    S: np.ndarray
    log_likelihood: float


def gate_threshold(probability: float) -> float:
    """The ``probability`` quantile of chi2 with one degree of freedom."""
    return float(chi2.ppf(probability, df=1))


def predict(x: np.ndarray, P: np.ndarray, Phi: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Prediction step. ``P`` may cover only the leading ``len(P)`` states of ``x``.

    x- = Phi x;   P- = Phi_f P Phi_f^T + Q_f   (``_f``: the leading block of size len(P))
    """
    nf = P.shape[0]
    x_pred = Phi @ x                                   # x- = Phi x
    Pf = Phi[:nf, :nf]
    P_pred = Pf @ P @ Pf.T + Q[:nf, :nf]               # P- = Phi P Phi^T + Q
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
        Reject a measurement whose ``y_i^2 / S_ii`` exceeds this (see :func:`gate_threshold`).

    Returns
    -------
    x+, P+, Innovation
    """
    m_all, n_lead = H.shape
    offered = np.ones(m_all, bool) if offered is None else np.asarray(offered, bool)
    rejected = np.zeros(m_all, bool)
    idx = np.flatnonzero(offered)
    if idx.size and gate is not None:
        Hv = H[idx]
        PHt = P[:, :n_lead] @ Hv.T
        s_diag = np.einsum("ij,ji->i", Hv, PHt[:n_lead]) + r_var
        y = z[idx] - Hv @ x[:n_lead]
        bad = y * y > gate * s_diag
        if bad.any():
            rejected[idx[bad]] = True
            idx = idx[~bad]
    used = np.zeros(m_all, bool)
    used[idx] = True
    if idx.size == 0:
        return x, P, Innovation(used, rejected, np.zeros(0), np.zeros((0, 0)), 0.0)

    Hv = H[idx]
    PHt = P[:, :n_lead] @ Hv.T                         # P H^T           (nf, m)
    S = Hv @ PHt[:n_lead]                              # S = H P H^T + R (m, m)
    S[np.diag_indices_from(S)] += r_var
    y = z[idx] - Hv @ x[:n_lead]                       # y = z - H x-
    L, info = lapack.dpotrf(S, lower=1, clean=1)       # S = L L^T
    if info != 0:
        raise np.linalg.LinAlgError(f"innovation covariance S is not positive definite (dpotrf info={info})")
    S_inv, _ = lapack.dpotri(L, lower=1)               # S^-1 from its Cholesky factor
    S_inv = np.tril(S_inv) + np.tril(S_inv, -1).T
    K = PHt @ S_inv                                    # K = P H^T S^-1
    nf = P.shape[0]
    x_post = x.copy()
    x_post[:nf] += K @ y                               # x+ = x- + K y
    LP = P - K @ PHt.T                                 # (I - K H) P
    P_post = LP + (r_var * K - LP[:, :n_lead] @ Hv.T) @ K.T   # ... (I - K H)^T + K R K^T
    P_post = 0.5 * (P_post + P_post.T)
    mahal = float(y @ S_inv @ y)
    log_det = 2.0 * float(np.log(np.diag(L)).sum())
    ll = -0.5 * (mahal + log_det + idx.size * _LOG_2PI)
    return x_post, P_post, Innovation(used, rejected, y, S, ll)
