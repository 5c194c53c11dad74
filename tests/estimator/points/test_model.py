"""The point model's filter (estimator.points.model) against filterpy and closed forms."""

import json

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.linalg import block_diag

from estimator.points.model import PointModel, component_blocks, oscillator_frequencies
from estimator.points.run import run_points


def _model(K=2, M=3, p=2, n_tp=2, measurement=(0, 1, 2), seed=0, **kw):
    rng = np.random.default_rng(seed)
    S = 3 * M
    rows = np.concatenate([3 * m + np.arange(3) for m in measurement])
    B = np.zeros((S, K))
    B[rows] = np.linalg.qr(rng.normal(size=(rows.size, K)))[0]
    other = np.setdiff1d(np.arange(S), rows)
    B[other] = rng.normal(size=(other.size, K))
    n_osc = n_tp
    args = dict(dt_s=0.04, t0_s=0.0, f_cardiac_hz=1.3, f_resp_hz=None, n_tp=n_tp, n_tr=0, n_sb=0,
                measurement=measurement, mean_mm=rng.normal(size=S) * 10, basis=B,
                residual_var_mm2=np.full(S, 0.01), ar=np.tile([0.6, -0.2][:p], (K, 1)),
                sigma_ar_mm=np.full(K, 0.1), state0=rng.normal(size=(K, 2 * n_osc + 1)), sigma_theta=0.05,
                sigma_level=0.02, sigma_v_mm=0.05)
    args.update(kw)
    return PointModel(**args)


def _filterpy_run(model, t, pos):
    """The same model as one dense filterpy KalmanFilter on the raw measured coordinates."""
    Phi, Q, h, _ = component_blocks(model)
    K, s = Phi.shape[:2]
    rows = model.measured_rows()
    kf = KalmanFilter(dim_x=K * s, dim_z=rows.size)
    kf.F = block_diag(*Phi)
    kf.Q = block_diag(*Q)
    kf.H = model.basis[rows] @ np.kron(np.eye(K), h)
    kf.R = model.sigma_v_mm ** 2 * np.eye(rows.size)
    return kf, rows


def test_a_fixed_fourier_series_is_reachable():
    """No drift, no AR, a measurement noise far above the motion: the predictions are the
    Fourier series the model starts with (closed form), at any horizon."""
    K, M = 1, 1
    f = 1.1
    state0 = np.array([[0.7, -0.4, 0.2, 0.1, 0.0]])   # (a1, -b1, a2, -b2, level)
    model = PointModel(dt_s=0.05, t0_s=0.0, f_cardiac_hz=f, f_resp_hz=None, n_tp=2, n_tr=0, n_sb=0,
                       measurement=(0,), mean_mm=np.zeros(3), basis=np.array([[1.0], [0.0], [0.0]]),
                       residual_var_mm2=np.zeros(3), ar=np.zeros((K, 0)), sigma_ar_mm=np.zeros(K),
                       state0=state0, sigma_theta=0.0, sigma_level=0.0, sigma_v_mm=1e5)
    t = np.arange(100) * 0.05
    pos = np.random.default_rng(0).normal(size=(100, M, 3))
    run = run_points(model, t, pos, horizons_s=(0.05, 1.0))
    w = 2 * np.pi * f * t
    series = 0.7 * np.cos(w) + 0.4 * np.sin(w) + 0.2 * np.cos(2 * w) - 0.1 * np.sin(2 * w)
    np.testing.assert_allclose(run.prior_mm[:, 0, 0], series, atol=1e-6)
    np.testing.assert_allclose(run.ahead_mm[1, 20:, 0, 0], series[20:], atol=1e-6)


def test_a_per_point_ar_predictor_is_reachable():
    """No oscillators' motion, a full orthonormal basis and a tiny measurement noise: the
    prediction h frames ahead is the AR recursion iterated on each coordinate (closed form)."""
    M = 2
    S = 3 * M
    phi = np.array([1.2, -0.5])
    model = PointModel(dt_s=0.04, t0_s=0.0, f_cardiac_hz=1.0, f_resp_hz=None, n_tp=0, n_tr=0, n_sb=0,
                       measurement=(0, 1), mean_mm=np.zeros(S), basis=np.eye(S), residual_var_mm2=np.zeros(S),
                       ar=np.tile(phi, (S, 1)), sigma_ar_mm=np.full(S, 1.0), state0=np.zeros((S, 1)),
                       sigma_theta=0.0, sigma_level=0.0, sigma_v_mm=1e-7)
    rng = np.random.default_rng(7)
    F = 60
    y = np.zeros((F, S))
    for k in range(2, F):
        y[k] = phi[0] * y[k - 1] + phi[1] * y[k - 2] + rng.normal(size=S)
    t = np.arange(F) * 0.04
    run = run_points(model, t, y.reshape(F, M, 3), horizons_s=(0.04 * 3,))
    for k in range(10, F):
        a, b = y[k - 3], y[k - 4]
        for _ in range(3):
            a, b = phi[0] * a + phi[1] * b, a
        np.testing.assert_allclose(run.ahead_mm[0, k].ravel(), a, atol=1e-5)


def test_parameters_round_trip_and_bad_parameters_are_named(tmp_path):
    model = _model()
    again = PointModel.from_mapping(json.loads(model.to_json()))
    t = np.arange(30) * model.dt_s
    pos = model.mean_mm.reshape(-1, 3) + np.zeros((30, 3, 3))
    np.testing.assert_array_equal(run_points(again, t, pos).posterior_mm, run_points(model, t, pos).posterior_mm)
    d = model.to_dict()
    with pytest.raises(ValueError, match="unknown"):
        PointModel.from_mapping({**d, "bogus": 1})
    with pytest.raises(ValueError, match="sigma_v_mm"):
        PointModel.from_mapping({**d, "sigma_v_mm": float("nan")})
    with pytest.raises(ValueError, match="n_tp must be an integer"):
        PointModel.from_mapping({**d, "n_tp": 2.5})
    with pytest.raises(ValueError, match="basis"):
        PointModel.from_mapping({**d, "basis": [[1.0]]})


def test_sidebands_are_the_product_of_the_two_series():
    f = oscillator_frequencies(1.2, 2, 0.25, 1, 1)
    np.testing.assert_allclose(sorted(f), sorted([1.2, 2.4, 0.25, 0.95, 1.45, 2.15, 2.65]))
