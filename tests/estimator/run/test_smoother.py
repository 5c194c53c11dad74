"""The RTS smoother against filterpy's ``rts_smoother`` (unmasked data) and against the dense
batch least-squares solution of the same linear-Gaussian problem (masked data)."""

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from estimator import MembraneConfig, MembraneEstimator, ModelParams
from estimator.model.simulate import sample_model
from estimator.run.smoother import smooth


def _config(n=8, seed=0, **kw):
    rng = np.random.default_rng(seed)
    r = 60 * np.sqrt(rng.uniform(0.02, 0.8, n))
    phi = rng.uniform(-np.pi, np.pi, n)
    kw = {"frequency": "fixed", **kw}
    model = ModelParams(M=1, N=1, n_tp=2, n_te=1, acquire_s=None, omega=2 * np.pi * 1.1, gate_probability=None,
                        **kw)
    return MembraneConfig.from_model(model, marker_r_mm=r, marker_phi=phi, radius_mm=60.0,
                                     measurement=tuple(range(n - 2)))


def test_smoother_equals_filterpy_rts_on_unmasked_data():
    cfg = _config()
    t = np.arange(120) / 72
    measured, _ = sample_model(cfg, t, rng=1)
    res = smooth(cfg, t, measured)
    est = MembraneEstimator(cfg, backend="numpy")
    n, meas = est.n_state, list(cfg.measurement)
    Phi, Q = est.transition(1 / 72)
    kf = KalmanFilter(dim_x=n, dim_z=len(meas))
    kf.x, kf.P = est.x.copy(), est.P.copy()
    kf.H = np.zeros((len(meas), n))
    kf.H[:, est.measurement_columns] = est.H
    kf.R = cfg.sigma_v_mm**2 * np.eye(len(meas))
    Fs = [np.eye(n)] + [Phi] * (t.size - 1)             # no prediction before the first update
    Qs = [np.zeros((n, n))] + [Q] * (t.size - 1)
    mu, cov, _, _ = kf.batch_filter(measured[:, meas], Fs=Fs, Qs=Qs)
    xs, Ps, _, _ = kf.rts_smoother(mu, cov, Fs, Qs)
    scale = np.abs(xs).max(axis=0) + 1e-300
    np.testing.assert_allclose(res.states / scale, xs / scale, atol=1e-9, rtol=0)
    rows = est.H_markers
    np.testing.assert_allclose(res.mean_mm, xs[:, : est.n_ef] @ rows.T, atol=1e-9)
    std = np.sqrt(np.einsum("ij,fjk,ik->fi", rows, Ps[:, : est.n_ef, : est.n_ef], rows))
    np.testing.assert_allclose(res.std_mm, std, rtol=1e-7, atol=1e-9)
    assert res.segments == [(0, t.size)]


def _batch_least_squares(est, Phi, Q, t, Z, mask):
    """The smoothed means and marginal covariances of all states from the joint Gaussian of the
    whole run, by dense weighted least squares: prior on x_0, transitions, measurements."""
    n, F = est.n_state, t.size
    H = np.zeros((est.H.shape[0], n))
    H[:, est.measurement_columns] = est.H
    Lq = np.linalg.cholesky(np.linalg.inv(Q))          # whitening: ||Lq^T r||^2 = r^T Q^-1 r
    L0 = np.linalg.cholesky(np.linalg.inv(est.P))
    rows, rhs = [], []

    B = np.zeros((n, F * n))
    B[:, :n] = L0.T
    rows.append(B)
    rhs.append(L0.T @ est.x)
    for k in range(1, F):
        B = np.zeros((n, F * n))
        B[:, k * n:(k + 1) * n] = Lq.T
        B[:, (k - 1) * n:k * n] = -Lq.T @ Phi
        rows.append(B)
        rhs.append(np.zeros(n))
    s = est.config.sigma_v_mm
    for k in range(F):
        seen = mask[k]
        if seen.any():
            B = np.zeros((seen.sum(), F * n))
            B[:, k * n:(k + 1) * n] = H[seen] / s
            rows.append(B)
            rhs.append(Z[k, seen] / s)
    A, b = np.vstack(rows), np.concatenate(rhs)
    N = A.T @ A
    mean = np.linalg.solve(N, A.T @ b).reshape(F, n)
    cov = np.linalg.inv(N)
    marg = np.stack([cov[k * n:(k + 1) * n, k * n:(k + 1) * n] for k in range(F)])
    return mean, marg


def test_smoother_equals_batch_least_squares_with_missing_measurements():
    cfg = _config(n=6, sigma_theta=0.5, sigma_w=0.5)
    t = np.arange(30) / 72
    measured, _ = sample_model(cfg, t, rng=2, missing=0.5)
    measured[5:9] = np.nan                                   # whole frames missing too
    res = smooth(cfg, t, measured)
    est = MembraneEstimator(cfg, backend="numpy")
    Phi, Q = est.transition(1 / 72)
    assert np.linalg.eigvalsh(Q).min() > 0                   # the batch problem needs Q^-1
    meas = list(cfg.measurement)
    Z = measured[:, meas]
    mean, marg = _batch_least_squares(est, Phi, Q, t, np.nan_to_num(Z), np.isfinite(Z))
    scale = np.abs(mean).max(axis=0) + 1e-300
    np.testing.assert_allclose(res.states / scale, mean / scale, atol=1e-6, rtol=0)
    rows = est.H_markers
    std = np.sqrt(np.einsum("ij,fjk,ik->fi", rows, marg[:, : est.n_ef, : est.n_ef], rows))
    np.testing.assert_allclose(res.std_mm, std, rtol=1e-5)


def test_smoothing_beats_filtering_at_held_out_markers():
    cfg = _config(n=10)
    t = np.arange(400) / 72
    measured, clean = sample_model(cfg, t, rng=3, missing=0.5)
    from estimator import run_filter
    run = run_filter(cfg, t, measured, horizons_s=(0.0,))
    res = smooth(cfg, t, measured)
    held = [m for m in range(cfg.n_markers) if m not in cfg.measurement]
    e_f = np.abs(run.posterior_mm[50:, held] - clean[50:, held]).mean()
    e_s = np.abs(res.mean_mm[50:, held] - clean[50:, held]).mean()
    assert e_s < e_f
    assert np.all(res.std_mm[50:] <= run.posterior_std_mm[50:] * (1 + 1e-9))


def test_smoother_refuses_setpoint_and_too_much_memory():
    cfg = _config()
    t = np.arange(10) / 72
    with pytest.raises(ValueError, match="augmented"):
        smooth(cfg.replace(method="setpoint"), t, np.zeros((10, cfg.n_markers)))
    with pytest.raises(ValueError, match="needs .* GB"):
        smooth(cfg, t, np.zeros((10, cfg.n_markers)), max_bytes=1000)


def test_the_compiled_smoothers_memory_bound_is_what_its_forward_run_keeps():
    """``smoother_bytes`` on the compiled path against the bytes its forward run really stores
    (every measurement offered: the bound's worst case), and below the numpy path's three
    matrices a frame; a run that fits the first and not the second is smoothed (on the compiled
    kernel)."""
    from estimator.filter.compiled import run_compiled
    from estimator.run.smoother import smoother_bytes

    cfg = _config(frequency="track", sigma_omega=0.3)
    t = np.arange(200) / 72
    measured, _ = sample_model(cfg, t, rng=2)
    est = MembraneEstimator(cfg)
    store: dict = {}
    run_compiled(est, t, measured, store=store)
    kept = sum(store[k].nbytes for k in ("P_post", "W", "Hb", "yb", "tab", "Df", "m", "off"))
    bound = smoother_bytes(t.size, cfg)
    assert kept == bound
    assert bound < smoother_bytes(t.size, cfg, backend="numpy") == 24 * t.size * est.n_state ** 2
    res = smooth(cfg, t, measured, max_bytes=int(1.5 * bound))
    assert res.mean_mm.shape == (t.size, cfg.n_markers) and np.isfinite(res.mean_mm).all()
    with pytest.raises(ValueError, match="needs .* GB"):
        smooth(cfg, t, measured, max_bytes=bound - 1)


def test_filter_and_smooth_is_the_filter_and_the_smoother_from_one_pass():
    """One forward pass for both: its filtered run equals the numpy filter frame by frame, and its
    smoothed run the numpy smoother, to 1e-9; the setpoint method is filtered and not smoothed."""
    from estimator import run_filter
    from estimator.run.smoother import filter_and_smooth

    cfg = _config(n=12, sigma_theta=0.3, frequency="track", sigma_omega=0.3)
    t = np.arange(400) / 72
    measured, _ = sample_model(cfg, t, rng=5, missing=0.4)
    cfg = cfg.replace(omega=cfg.omega * 1.02)
    run, sm = filter_and_smooth(cfg, t, measured, horizons_s=(0.05, 0.2), log=lambda *a: None)
    ref = run_filter(cfg, t, measured, horizons_s=(0.05, 0.2), backend="numpy")
    for name in ("prior_mm", "prior_std_mm", "posterior_mm", "ahead_mm"):
        np.testing.assert_allclose(getattr(run, name), getattr(ref, name), atol=1e-9, rtol=0, err_msg=name)
    b = smooth(cfg, t, measured, backend="numpy")
    np.testing.assert_allclose(sm.mean_mm, b.mean_mm, atol=1e-9, rtol=0)
    np.testing.assert_allclose(sm.std_mm, b.std_mm, atol=1e-9, rtol=1e-9)
    said = []
    run, sm = filter_and_smooth(cfg.replace(method="setpoint", frequency="fixed"), t, measured, log=said.append, horizons_s=(0.05, 0.1, 0.2))
    assert sm is None and "augmented" in said[0] and run.prior_mm.shape == (400, 12)
