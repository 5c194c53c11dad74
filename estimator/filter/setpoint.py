"""The paper's excitation reconstruction, the setpoint method (IV-B).

``'augmented'``
    The oscillator states ``z`` of the Fourier series are part of the Kalman state and
    estimated jointly with ``alpha, alpha'`` (linear, so the filter stays optimal for the
    model); ``sigma_theta`` is their random-walk drift.
``'setpoint'``
    The paper's method. The filter state is ``beta = (alpha, alpha')``; ``z`` is a known
    input computed from Fourier coefficients fitted to setpoints. After each filter step
    ``alpha''`` is taken as the backward difference of the posterior ``alpha'``,
    ``(alpha'_k - alpha'_k-1) / dt``; this is a central difference at the midpoint of the
    step, so the setpoint ``p^S = X^+ (rho Psi alpha'' + d Psi alpha' - mu Psi_mu alpha)``
    (Eq. (12) solved for ``p``) is formed there, with ``alpha``, ``alpha'`` averaged over
    the step, and assigned the midpoint time. ``theta`` is fitted over a sliding window
    (Eq. (13), :class:`~estimator.model.excitation.SlidingFourierFit`) and the fitted series
    drives the next prediction (exactly, through the oscillator states). Steps longer than
    a tenth of a period give no setpoint (the difference would not resolve the excitation).
    No setpoints are taken during the first ``setpoint_warmup_periods`` periods: the filter's
    start-up transient (from the prior) makes huge accelerations, and fed back as the input
    they could drive the fit away (seen on simulated recordings).
    The discrete process noise of ``beta`` includes the effect of the input's drift
    ``sigma_theta`` within a step.

:class:`SetpointReconstruction` is held by :class:`estimator.MembraneEstimator` with this method.
"""

from __future__ import annotations

import numpy as np

from common.units import period_s
from estimator.model.excitation import SlidingFourierFit, coefficients_to_state

__all__ = ["SetpointReconstruction"]


class SetpointReconstruction:
    """The setpoint method's excitation: setpoints from the posterior's motion, Eq. (12) solved for
    ``p``, fitted by Eq. (13) over a sliding window; the fitted series is the next input.

    Parameters
    ----------
    config : MembraneConfig
    dynamics : MembraneDynamics
    """

    def __init__(self, config, dynamics):
        self.config = c = config
        col = dynamics.colloc
        self.n_ef = dynamics.n_ef
        # Setpoints, Eq. (12) solved for p: p^S = W_acc a'' + W_vel a' + W_pos a.
        # Eq. (12) is projected onto the modes by Psi^+ (as the reduced system (14) is) and
        # then solved for p with b = Psi^+ X: p^S = b^+ Psi^+ (rho Psi a'' + d Psi a' - mu Psi_mu a).
        # Solving Eq. (12) with X^+ directly would return gamma p for a motion of the model
        # itself, gamma = |proj_Psi X|^2 / |X|^2 < 1 whenever X is not in the range of Psi
        # (uniform pressure is not): a systematic under-estimate of the excitation.
        Psi_p = np.linalg.pinv(col.Psi)
        Wp = np.linalg.pinv(Psi_p @ col.X) @ Psi_p
        self.W_acc = c.rho * Wp @ col.Psi
        self.W_vel = c.d * Wp @ col.Psi
        self.W_pos = -c.mu * Wp @ col.Psi_mu
        self.restart()

    def restart(self) -> None:
        """A new fit (the run's start, after a long pause)."""
        c = self.config
        self.fit = SlidingFourierFit(c.n_te, c.n_tp, c.omega, c.setpoint_window_s)

    def reconstruct(self, x_before: np.ndarray, t_before: float | None, x: np.ndarray, t: float,
                    t_first: float) -> None:
        """Fit Eq. (13) with the setpoint of the step from ``(x_before, t_before)`` to the
        posterior ``(x, t)`` and write the fitted series into ``x[z]`` (in place); ``t_first`` is
        the segment's first update (the warm-up counts from there)."""
        n, nb = self.n_ef, 2 * self.n_ef
        period = period_s(self.config.omega)
        warm = t - t_first >= self.config.setpoint_warmup_periods * period
        if warm and t_before is not None and 0 < t - t_before <= 0.1 * period:
            dt = t - t_before
            a0, v0 = x_before[:n], x_before[n:nb]
            a1, v1 = x[:n], x[n:nb]
            acc = (v1 - v0) / dt
            setpoint = self.W_acc @ acc + self.W_vel @ (0.5 * (v0 + v1)) + self.W_pos @ (0.5 * (a0 + a1))
            self.fit.add(t - 0.5 * dt, setpoint)
        x[nb:] = coefficients_to_state(self.fit.coefficients(), t, self.config.omega)
