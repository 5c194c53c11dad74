"""Read-out rows of the filter's state: what a point's deflection reads (Eq. (7)) and its
standard deviation.

- :func:`readout_rows`: a point's row over the measured columns ``(alpha, static states)``;
- :func:`readout_index`: the states a point's deflection reads (the modes, the frame states);
- :func:`modal_std`: the standard deviation of ``psi^T alpha`` under a covariance of ``alpha``.

:class:`estimator.MembraneEstimator` reads its state out through them::

    rows = readout_rows(config, psi, r, phi)        # (P, N_EF + n_static)
    mean = rows @ x[columns]
"""

from __future__ import annotations

import numpy as np

__all__ = ["modal_std", "readout_index", "readout_rows"]


def readout_rows(config, psi: np.ndarray, r: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """The read-out rows ``[psi, static]`` of points ``(r, phi)`` with eigenfunction rows ``psi``
    (P, N_EF): a measurement marker's own offset state (where the rows are every marker's, in
    order), and the residual frame's offset and tilts ``[1, x / a, y / a]`` at every point."""
    rows = [psi]
    if config.rest_offsets:
        off = np.zeros((psi.shape[0], len(config.measurement)))
        if psi.shape[0] == config.n_markers:
            for j, m in enumerate(config.measurement):
                off[m, j] = 1.0
        rows.append(off)
    if config.frame_states:
        a = config.radius_mm
        rows.append(np.column_stack([np.ones(r.size), r * np.cos(phi) / a, r * np.sin(phi) / a]))
    return np.ascontiguousarray(np.hstack(rows))


def readout_index(config, n_state: int) -> np.ndarray:
    """The state indices that :func:`estimator.run.filter_run.point_rows` reads: the modal
    amplitudes, then the frame states (the last three of the state, :func:`readout_rows`) when
    the model has them."""
    n_ef = config.n_ef
    if not config.frame_states:
        return np.arange(n_ef)
    return np.concatenate([np.arange(n_ef), np.arange(n_state - 3, n_state)])


def modal_std(psi: np.ndarray, P_alpha: np.ndarray) -> np.ndarray:
    """Standard deviation of the deflection ``psi^T alpha`` (Eq. (7)) under ``cov(alpha) = P_alpha``.

    Parameters
    ----------
    psi : ndarray of shape (P, N_EF) or (N_EF,)
        Eigenfunction rows of the points (``basis.values``).
    P_alpha : ndarray of shape (N_EF, N_EF), or (F, N_EF, N_EF) for a series of frames

    Returns
    -------
    ndarray of shape (P,), (F, P), (F,) or ()
    """
    psi = np.asarray(psi, dtype=np.float64)
    if P_alpha.ndim == 2:
        var = ((psi @ P_alpha) * psi).sum(axis=-1)   # a BLAS product: several times faster than einsum here
    else:
        var = np.einsum("...i,kij,...j->k...", psi, P_alpha, psi)
    return np.sqrt(np.maximum(var, 0.0))
