"""The point model's Kalman filter over a run (:func:`run_points`).

When every measured coordinate of a frame is present the filter is one small filter per component
(vectorised over them); a frame that sees only some measured points couples the components, and
such a run uses the joint filter (dense, slower). With a tracked cardiac phase (the model's
``track_phase``) each frame's oscillators turn by the fundamental the measured trajectory so far
shows (:func:`oscillator_angles`). The predictions ahead are the filter's own, or where the model has
them its direct predictions (:mod:`estimator.points.direct`)::

    run = run_points(model, t, position_mm, horizons_s=(0.04, 0.4))
    run.ahead_mm[1]                     # every point 0.4 s ahead, (F, M, 3) mm
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import block_diag

from estimator.points.direct import causal_period
from estimator.points.model import PointModel, component_blocks, initial_state, oscillator_orders
from estimator.run.horizon import lead_source_frames

__all__ = ["PHASE_TRACK_BAND", "PointRun", "ahead_components", "oscillator_angles", "run_points"]

#: A tracked cardiac fundamental is kept within these factors of the fitted one.
PHASE_TRACK_BAND = (0.8, 1.25)


@dataclass(frozen=True, eq=False)
class PointRun:
    """What :func:`run_points` computed, F frames, M markers, H horizons (world frame, mm)."""

    t: np.ndarray
    horizons_s: np.ndarray
    prior_mm: np.ndarray           # (F, M, 3)
    prior_cov_mm2: np.ndarray      # (F, M, 3, 3)
    posterior_mm: np.ndarray       # (F, M, 3)
    posterior_cov_mm2: np.ndarray  # (F, M, 3, 3)
    ahead_mm: np.ndarray           # (H, F, M, 3)
    log_likelihood: np.ndarray     # (F,)
    nis: np.ndarray                # (F,)
    used: np.ndarray               # (F, M) bool
    locked: np.ndarray             # (F,) bool
    joint: bool                    # True when the joint (dense) filter ran
    posterior_states: np.ndarray | None = None   # (F, K, s): each component's posterior state
    angles: np.ndarray | None = None             # (F, n_osc): each frame's rotation (tracked phase), rad

    @property
    def total_log_likelihood(self) -> float:
        return float(self.log_likelihood.sum())


def _check_times(model: PointModel, t: np.ndarray) -> None:
    if t.size >= 2:
        dt = np.diff(t)
        bad = np.flatnonzero(np.abs(dt - model.dt_s) > 0.01 * model.dt_s)
        if bad.size:
            k = int(bad[0])
            raise ValueError(f"the point model steps once per frame of {model.dt_s:g} s, but frames {k} -> {k + 1} are "
                             f"{dt[k]:g} s apart ({bad.size} such steps): it needs uniform frame times")


def _readout_cov(B: np.ndarray, theta_cov: np.ndarray, resid: np.ndarray, M: int) -> np.ndarray:
    """(F, M, 3, 3) covariance of every marker's position from the components' covariance
    (F, K, K) (or their variances (F, K)) and the unexplained variance ``resid`` (3 M,)."""
    Bm = B.reshape(M, 3, -1)
    if theta_cov.ndim == 2:
        cov = np.einsum("mik,fk,mjk->fmij", Bm, theta_cov, Bm)
    else:
        cov = np.einsum("mik,fkl,mjl->fmij", Bm, theta_cov, Bm)
    return cov + np.eye(3) * resid.reshape(M, 3)[None, :, :, None]


def run_points(model: PointModel, t, position_mm, *, horizons_s=(), joint: bool | None = None) -> PointRun:
    """The point model's Kalman filter over frames ``t`` of marker positions (F, M, 3), NaN
    where a marker is missing; only the model's measurement markers are used.

    Returns the prior, posterior and ahead 3-D positions of every marker (the rule of
    :func:`estimator.run.filter_run.lead_source_frames`) and the innovation log-likelihood per frame.
    ``joint`` forces the joint (dense) filter (True) or refuses it (False); by default it runs
    only when some frame sees part of the measured coordinates.
    """
    t = np.asarray(t, dtype=np.float64)
    pos = np.asarray(position_mm, dtype=np.float64)
    M = model.n_markers
    if pos.ndim != 3 or pos.shape[1:] != (M, 3) or pos.shape[0] != t.size:
        raise ValueError(f"positions must be (F = {t.size}, M = {M}, 3), got {pos.shape}")
    _check_times(model, t)
    F, K, s = t.size, model.n_components, model.block_size
    rows = model.measured_rows()
    Bm = model.basis[rows]
    Y = pos.reshape(F, 3 * M)[:, rows] - model.mean_mm[rows]
    seen = np.isfinite(Y)
    partial = bool((seen.any(axis=1) & ~seen.all(axis=1)).any())
    if joint is None:
        joint = partial
    elif not joint and partial:
        raise ValueError("some frames see only part of the measured coordinates: the joint filter is needed")
    Phi, Q, h, _ = component_blocks(model)
    angles = oscillator_angles(model, Y, seen)                  # (F, n_osc): each frame's rotation, rad
    x, P = initial_state(model, float(t[0]) if F else model.t0_s)
    r_v = model.sigma_v_mm ** 2
    x_prior = np.empty((F, K, s))
    x_post = np.empty((F, K, s))
    ll = np.zeros(F)
    nis = np.full(F, np.nan)
    if joint:
        th_prior, th_post = _joint(Phi, Q, h, x, P, Y, seen, Bm, r_v, x_prior, x_post, ll, nis, angles)
    else:
        th_prior, th_post = _decoupled(Phi, Q, h, x, P, Y, seen, Bm, r_v, x_prior, x_post, ll, nis, angles)
    B = model.basis
    mean = model.mean_mm
    prior = (mean + (x_prior @ h) @ B.T).reshape(F, M, 3)
    post_filter = mean + (x_post @ h) @ B.T                              # (F, 3 M): the filter's own
    post = post_filter.copy()
    prior_cov = _readout_cov(B, th_prior, model.residual_var_mm2, M)
    post_cov = _readout_cov(B, th_post, model.residual_var_mm2, M)

    def filter_positions(n: int, frames: np.ndarray) -> np.ndarray:
        """The filter's prediction (len(frames), 3 M) of the frames ``n`` after ``frames``."""
        return mean + ahead_components(model, Phi, x_post[frames], None if angles is None else angles[frames], n) @ B.T

    direct = model.direct
    if direct is not None and F:
        period = direct.period(post_filter, model.dt_s)
        if 0 in direct.leads:                  # the markers not measured, now: from the measured ones
            tg = list(direct.targets)
            frames = np.arange(F)
            post[:, tg] += direct.predict(post_filter, period, {0: np.zeros((F, len(tg)))}, 0, frames)
        grid = np.array([g for g in direct.leads if g > 0])

        def direct_positions(n: int, frames: np.ndarray) -> np.ndarray:
            """The direct prediction of the frames ``n`` after ``frames``: at the grid's leads, and
            between two of them linearly in the lead."""
            g0, g1 = grid[grid <= n].max(), grid[grid >= n].min()
            disp = {g: filter_positions(g, frames) - post_filter[frames] for g in {int(g0), int(g1)}}
            d0 = direct.predict(post_filter, period, disp, int(g0), frames)
            if g1 == g0:
                return post_filter[frames] + d0
            d1 = direct.predict(post_filter, period, disp, int(g1), frames)
            w = (n - g0) / (g1 - g0)
            return post_filter[frames] + (1 - w) * d0 + w * d1
    post = post.reshape(F, M, 3)
    horizons = np.atleast_1d(np.asarray(horizons_s, dtype=np.float64))
    ahead = np.full((horizons.size, F, M, 3), np.nan)
    for hi, lead in enumerate(horizons):
        src = lead_source_frames(t, lead)
        ok = src >= 0
        for n in np.unique(np.arange(F)[ok] - src[ok]):
            ks = np.flatnonzero(ok & (np.arange(F) - src == n))
            if direct is not None and grid.size and 1 <= n <= grid.max():
                ahead[hi, ks] = direct_positions(int(n), src[ks]).reshape(-1, M, 3)
            else:
                ahead[hi, ks] = filter_positions(int(n), src[ks]).reshape(-1, M, 3)
    used = np.zeros((F, M), bool)
    used[:, list(model.measurement)] = seen.reshape(F, -1, 3).all(axis=2)
    # locked: the filter's state has seen a full cardiac period of measurements
    n_period = int(np.ceil(1.0 / (model.f_cardiac_hz * model.dt_s)))
    locked = np.cumsum(seen.any(axis=1)) >= n_period
    return PointRun(t, horizons, prior, prior_cov, post, post_cov, ahead, ll, nis, used, locked, bool(joint), x_post,
                    angles)


def _rotate(Phi: np.ndarray, angles: np.ndarray) -> None:
    """The oscillator blocks of the component transitions ``Phi`` (K, s, s) set to rotations by
    ``angles`` (n_osc,), in place."""
    c, s = np.cos(angles), np.sin(angles)
    i = 2 * np.arange(angles.size)
    Phi[:, i, i], Phi[:, i, i + 1], Phi[:, i + 1, i], Phi[:, i + 1, i + 1] = c, -s, s, c


def _decoupled(Phi, Q, h, x, P, Y, seen, Bm, r_v, x_prior, x_post, ll, nis, angles):
    """One filter per component (every frame sees all measured coordinates or none)."""
    F, K = Y.shape[0], x.shape[0]
    Phi = Phi.copy()
    th_prior = np.empty((F, K))
    th_post = np.empty((F, K))
    n_perp = Bm.shape[0] - K
    for k in range(F):
        if k:
            if angles is not None:
                _rotate(Phi, angles[k - 1])            # the fundamental known at the frame before
            PhiT = Phi.transpose(0, 2, 1)
            x = np.einsum("kij,kj->ki", Phi, x)
            P = Phi @ P @ PhiT + Q
        x_prior[k] = x
        Ph = P @ h                                    # (K, s)
        var = Ph @ h                                  # (K,)
        th_prior[k] = var
        if seen[k, 0]:
            z = Y[k] @ Bm                             # the components' measurement
            S = var + r_v
            r = z - x @ h
            G = Ph / S[:, None]
            x = x + G * r[:, None]
            P = P - G[:, :, None] * Ph[:, None, :]
            perp = Y[k] - Bm @ z
            q = float(r @ (r / S)) + (float(perp @ perp) / r_v if n_perp > 0 else 0.0)
            ll[k] = -0.5 * (q + np.log(2 * np.pi * S).sum() + n_perp * np.log(2 * np.pi * r_v))
            nis[k] = q
            th_post[k] = var - (Ph * G).sum(axis=1)
        else:
            th_post[k] = var
        x_post[k] = x
    return th_prior, th_post


def _joint(Phi, Q, h, x, P, Y, seen, Bm, r_v, x_prior, x_post, ll, nis, angles):
    """The joint filter of all components (frames that see only some measured coordinates)."""
    F, K, s = Y.shape[0], x.shape[0], x.shape[1]
    Phi = Phi.copy()
    A = block_diag(*Phi)
    W = block_diag(*Q)
    Hth = np.kron(np.eye(K), h)                       # (K, K s): the components from the state
    xs = x.reshape(-1)
    Pj = block_diag(*P)
    th_prior = np.empty((F, K, K))
    th_post = np.empty((F, K, K))
    for k in range(F):
        if k:
            if angles is not None:
                _rotate(Phi, angles[k - 1])
                A = block_diag(*Phi)
            xs = A @ xs
            Pj = A @ Pj @ A.T + W
        x_prior[k] = xs.reshape(K, s)
        th_prior[k] = Hth @ Pj @ Hth.T
        obs = seen[k]
        if obs.any():
            H = Bm[obs] @ Hth
            PH = Pj @ H.T
            S = H @ PH + r_v * np.eye(int(obs.sum()))
            r = Y[k, obs] - H @ xs
            c = np.linalg.cholesky(S)
            a = np.linalg.solve(c, r)
            G = np.linalg.solve(c.T, np.linalg.solve(c, PH.T)).T
            xs = xs + G @ r
            Pj = Pj - G @ PH.T
            Pj = 0.5 * (Pj + Pj.T)
            ll[k] = -0.5 * (a @ a + 2 * np.log(np.diag(c)).sum() + obs.sum() * np.log(2 * np.pi))
            nis[k] = a @ a
        x_post[k] = xs.reshape(K, s)
        th_post[k] = Hth @ Pj @ Hth.T
    return th_prior, th_post


def oscillator_angles(model: PointModel, Y: np.ndarray, seen: np.ndarray) -> np.ndarray | None:
    """Each frame's rotation of each oscillator (F, n_osc), rad, with the tracked cardiac
    fundamental (``model.track_phase``): the causal period of the measured coordinates ``Y`` (F, m;
    a missing value holds the last seen); None at the fitted fundamental."""
    if not model.track_phase or Y.shape[0] == 0:
        return None
    Yf = np.where(seen, Y, np.nan)
    for k in range(1, Yf.shape[0]):                       # the last value seen, causally
        gap = np.isnan(Yf[k])
        Yf[k, gap] = Yf[k - 1, gap]
    T = causal_period(Yf, model.dt_s, 1.0 / (model.f_cardiac_hz * model.dt_s))
    lo, hi = PHASE_TRACK_BAND
    f = np.clip(1.0 / (T * model.dt_s), lo * model.f_cardiac_hz, hi * model.f_cardiac_hz)
    orders = oscillator_orders(model.n_tp, model.n_tr, model.n_sb, model.f_resp_hz is not None)
    f_r = 0.0 if model.f_resp_hz is None else model.f_resp_hz
    return 2 * np.pi * model.dt_s * (f[:, None] * orders[None, :, 0] + f_r * orders[None, :, 1])


def ahead_components(model: PointModel, Phi: np.ndarray, x: np.ndarray, angles: np.ndarray | None,
                     n: int) -> np.ndarray:
    """The components' values (len, K) ``n`` frames after states ``x`` (len, K, s): each oscillator
    rotated by ``n`` times its angle (the frame's, ``angles`` (len, n_osc); the fitted ones where
    None), the level held, the AR block by its companion's ``n``-th power."""
    no, s = 2 * model.n_osc, model.block_size
    if angles is None:
        angles = np.broadcast_to(2 * np.pi * model.frequencies_hz * model.dt_s, (x.shape[0], model.n_osc))
    c, sn = np.cos(n * angles)[:, None, :], np.sin(n * angles)[:, None, :]
    val = (x[..., 0:no:2] * c - x[..., 1:no:2] * sn).sum(axis=-1) + x[..., no]
    j = no + 1
    if s > j:
        An = np.stack([np.linalg.matrix_power(Phi[k, j:, j:], int(n)) for k in range(Phi.shape[0])])
        val = val + np.einsum("kt,fkt->fk", An[:, 0, :], x[..., j:])
    return val
