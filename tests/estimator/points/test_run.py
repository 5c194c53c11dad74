"""The point model's filter over a run (estimator/points/run.py) against filterpy (the dense filter on
the raw coordinates), and its predictions ahead against the prior once the data stop."""

import numpy as np
import pytest
from scipy.linalg import block_diag

from estimator.points.model import component_blocks, initial_state
from estimator.points.run import run_points

from .test_model import _filterpy_run, _model


def test_decoupled_and_joint_filters_equal_filterpy():
    model = _model()
    rng = np.random.default_rng(1)
    F = 120
    t = np.arange(F) * model.dt_s
    pos = model.mean_mm.reshape(-1, 3) + rng.normal(size=(F, 3, 3)) * 0.5
    pos[10:14] = np.nan                                       # whole frames missing: still decoupled
    fast = run_points(model, t, pos, horizons_s=(0.04, 0.2))
    joint = run_points(model, t, pos, horizons_s=(0.04, 0.2), joint=True)
    assert not fast.joint and joint.joint
    # filterpy, started where run_points starts (its own start is the model's, so take it from the joint run)
    kf, rows = _filterpy_run(model, t, pos)
    _, _, h, _ = component_blocks(model)
    x0, P0 = initial_state(model, float(t[0]))
    K, s = x0.shape
    kf.x = x0.reshape(-1, 1)
    kf.P = block_diag(*P0)
    y = pos.reshape(F, -1)[:, rows] - model.mean_mm[rows]
    ll, post = [], []
    for k in range(F):
        if k:
            kf.predict()
        if np.isfinite(y[k]).all():
            kf.update(y[k].reshape(-1, 1))
            ll.append(kf.log_likelihood)
        else:
            ll.append(0.0)
        post.append(kf.x.ravel().copy())
    post = np.array(post)
    theta = post.reshape(F, K, s) @ h
    ref = (model.mean_mm + theta @ model.basis.T).reshape(F, 3, 3)
    np.testing.assert_allclose(fast.posterior_mm, ref, atol=1e-9)
    np.testing.assert_allclose(joint.posterior_mm, ref, atol=1e-9)
    np.testing.assert_allclose(fast.log_likelihood, ll, atol=1e-8)
    np.testing.assert_allclose(joint.log_likelihood, ll, atol=1e-8)
    np.testing.assert_allclose(fast.ahead_mm, joint.ahead_mm, atol=1e-9, equal_nan=True)
    np.testing.assert_allclose(fast.prior_cov_mm2, joint.prior_cov_mm2, atol=1e-9)


def test_partly_seen_frames_run_the_joint_filter_like_filterpy():
    model = _model(seed=2)
    rng = np.random.default_rng(3)
    F = 60
    t = np.arange(F) * model.dt_s
    pos = model.mean_mm.reshape(-1, 3) + rng.normal(size=(F, 3, 3)) * 0.3
    pos[5:30:3, 1] = np.nan                                   # one marker missing now and then
    run = run_points(model, t, pos)
    assert run.joint
    with pytest.raises(ValueError, match="joint filter"):
        run_points(model, t, pos, joint=False)
    assert not run.used[5, 1] and run.used[6, 1]


def test_ahead_predictions_equal_the_prior_after_the_data_stop():
    """A prediction 0.2 s (5 frames) ahead of frame k is what the filter predicts for frame k
    when it has seen nothing after frame k - 5 (an independent run with those frames missing)."""
    model = _model(seed=4)
    F = 80
    t = np.arange(F) * model.dt_s
    pos = model.mean_mm.reshape(-1, 3) + np.random.default_rng(5).normal(size=(F, 3, 3)) * 0.2
    run = run_points(model, t, pos, horizons_s=(0.2,))
    assert np.isnan(run.ahead_mm[0, :5]).all()
    for k in (5, 33, 79):
        cut = pos.copy()
        cut[k - 4:] = np.nan
        np.testing.assert_allclose(run.ahead_mm[0, k], run_points(model, t, cut).prior_mm[k], atol=1e-9)


def test_non_uniform_frame_times_are_refused():
    model = _model()
    t = np.arange(30) * model.dt_s
    t[10:] += 0.5
    with pytest.raises(ValueError, match="uniform frame times"):
        run_points(model, t, np.zeros((30, 3, 3)))
