"""Data drawn from the estimator's own linear-Gaussian model.

The membrane simulator (:mod:`simulator`) solves independent physics; this module instead
samples the state-space model the filter assumes, exactly:

    x_{k+1} = Phi(dt_k) x_k + w_k,  w_k ~ N(0, Q(dt_k)),      y_k = H x_k + v_k,  v_k ~ N(0, sigma_v^2 I),

with ``(Phi, Q)`` the exact discretisation of :class:`~estimator.model.dynamics.MembraneDynamics`
and ``H`` the eigenfunctions at the markers (Eq. (7)). Identification is checked on such
data: with the model right by construction, a fit must recover the parameters it was drawn
with, within its standard errors.
"""

from __future__ import annotations

import numpy as np

from estimator.model.config import MembraneConfig
from estimator.model.dynamics import MembraneDynamics
from estimator.model.modes import eigenfunctions_at

__all__ = ["sample_model"]


def sample_model(config: MembraneConfig, t: np.ndarray, *, rng: np.random.Generator | int = 0,
                 missing: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Sample deflections at every marker of ``config`` from its model (fixed frequencies).

    The state starts at rest (``alpha = alpha' = 0``) with the excitation's oscillator states
    drawn with the filter's prior standard deviation of a force (``initial_std_mm mu k_1^2``).

    Parameters
    ----------
    config : MembraneConfig
        Without static states (marker offsets, frame): those are properties of a tracker.
    t : ndarray of shape (F,)
        Increasing times, s.
    rng : numpy Generator or int seed
    missing : float in [0, 1)
        Fraction of measurements set to NaN, independently per marker and frame.

    Returns
    -------
    measured : ndarray of shape (F, n_markers)
        Noisy deflections, mm, NaN where missing.
    deflection : ndarray of shape (F, n_markers)
        The noise-free deflections.
    """
    if config.n_static:
        raise ValueError("sample_model draws the membrane's model: turn off rest_offsets and frame_states")
    if not 0.0 <= missing < 1.0:
        raise ValueError(f"missing must be in [0, 1), got {missing!r}")
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1 or t.size < 1 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise ValueError("t must be a 1-D array of finite, strictly increasing times")
    rng = np.random.default_rng(rng)
    dyn = MembraneDynamics(config)
    psi = eigenfunctions_at(dyn.basis, np.asarray(config.marker_r_mm), np.asarray(config.marker_phi))[0]
    nb, n = 2 * dyn.n_ef, dyn.n
    x = np.zeros(n)
    x[nb:] = rng.normal(0.0, config.initial_std_mm * config.mu * dyn.basis.k[0] ** 2, n - nb)
    clean = np.empty((t.size, psi.shape[0]))
    clean[0] = psi @ x[: dyn.n_ef]
    for k in range(1, t.size):
        Phi, Q = dyn.discretize(t[k] - t[k - 1])
        w, V = np.linalg.eigh(0.5 * (Q + Q.T))          # Q is PSD: sample through its eigenvectors
        x = Phi @ x + V @ (np.sqrt(np.maximum(w, 0.0)) * rng.standard_normal(n))
        clean[k] = psi @ x[: dyn.n_ef]
    measured = clean + config.sigma_v_mm * rng.standard_normal(clean.shape)
    if missing:
        measured[rng.uniform(size=measured.shape) < missing] = np.nan
    return measured, clean
