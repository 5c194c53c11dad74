"""The paper's setpoint method (estimator/setpoint.py) step by step against Eqs. (12) and (13)."""

import numpy as np
from filterpy.kalman import KalmanFilter

from estimator import MembraneEstimator

from .test_estimator import _masked_run, _paper


class _SetpointReference:
    """The paper's excitation reconstruction (end of Section III-A), written here from the
    equations: setpoints from Eq. (12), a least-squares fit of Eq. (13) over a sliding window.

    Eq. (12), ``mu Psi_mu a - d Psi a' - rho Psi a'' = -X p``, is projected onto the modes
    by ``Psi^+`` and solved for ``p`` by least squares: ``p^S = (Psi^+ X)^+ Psi^+ (rho Psi a''
    + d Psi a' - mu Psi_mu a)``, with ``a''`` the backward difference of the posterior ``a'``
    and ``a``, ``a'`` the averages over the step, at the step's midpoint. Eq. (13) is fitted
    by ``np.linalg.lstsq`` over the setpoints of the last ``window`` seconds (the mean only
    until they span a period; a ridge of ``1e-6`` times their number on the harmonics), as
    the estimator documents.
    """

    def __init__(self, cfg, colloc):
        self.cfg, self.n = cfg, colloc.Psi.shape[1]
        Psi_p = np.linalg.pinv(colloc.Psi)
        self.solve = np.linalg.pinv(Psi_p @ colloc.X) @ Psi_p
        self.Psi, self.Psi_mu = colloc.Psi, colloc.Psi_mu
        self.rows = []       # (t, p^S)
        self.t_first = None
        self.period = 2 * np.pi / cfg.omega

    def after_update(self, t, x_prev, t_prev, x_post):
        c, n = self.cfg, self.n
        if self.t_first is None:
            self.t_first = t
        warm = t - self.t_first >= c.setpoint_warmup_periods * self.period
        if warm and t_prev is not None and 0 < t - t_prev <= 0.1 * self.period:
            dt = t - t_prev
            a = 0.5 * (x_prev[:n] + x_post[:n])
            v = 0.5 * (x_prev[n:2 * n] + x_post[n:2 * n])
            acc = (x_post[n:2 * n] - x_prev[n:2 * n]) / dt
            rhs = c.rho * self.Psi @ acc + c.d * self.Psi @ v - c.mu * self.Psi_mu @ a      # Eq. (12)
            self.rows.append((t - 0.5 * dt, self.solve @ rhs))
        return self.excitation_state(t)

    def coefficients(self):
        c = self.cfg
        J = c.n_tp
        theta = np.zeros((c.n_te, 2 * J + 1))
        window = c.setpoint_window_s
        if not self.rows:
            return theta
        t_last = self.rows[-1][0]
        rows = [(tm, p) for tm, p in self.rows if tm >= t_last - window]
        tm = np.array([r[0] for r in rows])
        P = np.array([r[1] for r in rows])
        if tm[-1] - tm[0] < self.period:
            theta[:, 0] = P.mean(axis=0)
            return theta
        A = np.ones((tm.size, 2 * J + 1))                                          # Eq. (13)
        for j in range(1, J + 1):
            A[:, 2 * j - 1], A[:, 2 * j] = np.cos(j * c.omega * tm), np.sin(j * c.omega * tm)
        lam = np.sqrt(1e-6 * tm.size)
        ridge = lam * np.eye(2 * J + 1)[1:]
        sol = np.linalg.lstsq(np.vstack([A, ridge]), np.vstack([P, np.zeros((2 * J, c.n_te))]), rcond=None)[0]
        return sol.T

    def excitation_state(self, t):
        """Oscillator states of the fitted series at time t: (c, a cos + b sin, -a sin + b cos, ...)."""
        theta, w = self.coefficients(), self.cfg.omega
        z = theta.copy()
        for j in range(1, self.cfg.n_tp + 1):
            a, b = theta[:, 2 * j - 1], theta[:, 2 * j]
            z[:, 2 * j - 1] = a * np.cos(j * w * t) + b * np.sin(j * w * t)
            z[:, 2 * j] = -a * np.sin(j * w * t) + b * np.cos(j * w * t)
        return z.ravel()


def test_setpoint_method_step_by_step_against_eq_12_13():
    """The setpoint method against filterpy's filter on beta = (alpha, alpha') driven by the
    excitation that an independent implementation of Eqs. (12)-(13) reconstructs: every
    posterior, covariance and fitted series agrees to 1e-8."""
    cfg = _paper(method="setpoint", sigma_w=3.0, sigma_theta=2.0, n_tp=3)
    est = MembraneEstimator(cfg)
    nb = 2 * est.n_ef
    kf = KalmanFilter(dim_x=nb, dim_z=cfg.n_cp)
    kf.x, kf.P = est.x[:nb].reshape(-1, 1).copy(), est.P.copy()
    ref = _SetpointReference(cfg, est.dynamics.colloc)
    z = np.zeros(est.n_z)
    H = np.hstack([est.H, np.zeros((cfg.n_cp, est.n_ef))])
    rng = np.random.default_rng(11)
    t, t_prev, x_prev, fitted = 0.0, None, None, 0
    r_meas = np.asarray(cfg.marker_r_mm)[list(cfg.measurement)]
    for k in range(400):
        dt, mask = _masked_run(rng, cfg, k)
        t += dt
        u = 6 * np.sin(cfg.omega * t) * (1 - (r_meas / 60) ** 2) + rng.normal(0, 0.3, cfg.n_cp)
        if k:
            Phi, Q = est.dynamics.discretize(t - t_prev)
            kf.F, kf.Q, kf.B = Phi[:nb, :nb], Q[:nb, :nb], Phi[:nb, nb:]
            kf.predict(u=z.reshape(-1, 1))                   # the fitted excitation enters as a known input
        est.update(u, mask, t)
        if mask.any():
            kf.update(u[mask].reshape(-1, 1), R=cfg.sigma_v_mm**2 * np.eye(mask.sum()), H=H[mask])
        z = ref.after_update(t, x_prev, t_prev, kf.x.ravel())
        t_prev, x_prev = t, kf.x.ravel().copy()
        fitted += np.any(ref.coefficients()[:, 1:] != 0)
        scale = np.abs(kf.x).max()
        np.testing.assert_allclose(est.x[:nb], kf.x.ravel(), rtol=1e-8, atol=1e-8 * scale)
        np.testing.assert_allclose(est.P, kf.P, rtol=1e-8, atol=1e-8 * np.abs(kf.P).max())
        np.testing.assert_allclose(est.x[nb:], z, rtol=1e-8, atol=1e-8 * max(np.abs(z).max(), 1.0))
    assert fitted > 200  # the harmonics were fitted over most of the run, not only the mean
