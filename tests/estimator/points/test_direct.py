"""The direct predictions of the point model (estimator/points/direct.py): the causal period against a
signal of known rate, the convex weights against scipy's constrained least squares, causality, the
parameters file's round trip, and, against the ground truth of a simulated heart whose beat is not
sinusoidal and whose rate drifts, better forecasts than the filter alone."""

import numpy as np
import pytest
from scipy.optimize import minimize

from estimator.points.direct import _convex_weights, causal_period
from estimator.points.fit import fit_points
from estimator.points.model import PointModel
from estimator.points.run import run_points


def test_the_causal_period_follows_a_rate_step_and_sees_no_future():
    dt = 0.04
    k = np.arange(600)
    period = np.where(k < 300, 20.0, 25.0)                    # frames
    phase = np.cumsum(1.0 / period)
    x = np.column_stack([np.sin(2 * np.pi * phase), 0.5 * np.cos(4 * np.pi * phase)])
    T = causal_period(x, dt, default=30.0)
    assert T[:20].tolist() == [30.0] * 20                      # less than 1.5 periods: the default
    assert abs(T[250] - 20.0) < 0.3 and abs(T[590] - 25.0) < 0.3
    y = x.copy()
    y[301:] = np.random.default_rng(0).normal(size=y[301:].shape)
    np.testing.assert_array_equal(causal_period(y, dt, default=30.0)[:301], T[:301])


def test_the_convex_weights_are_the_constrained_least_squares():
    rng = np.random.default_rng(1)
    C = rng.normal(size=(200, 3))
    y = C @ np.array([0.6, 0.4, 0.0]) + 0.3 * rng.normal(size=200) + 0.5 * C[:, 2]
    w = _convex_weights(C, y)
    ref = minimize(lambda v: np.sum((y - C @ v) ** 2), np.full(3, 1 / 3), method="SLSQP", bounds=[(0, None)] * 3,
                   constraints={"type": "eq", "fun": lambda v: v.sum() - 1}, options={"ftol": 1e-14}).x
    np.testing.assert_allclose(w, ref, atol=1e-5)
    assert w.min() >= 0 and w.sum() == pytest.approx(1.0)


def _heart(F=700, seed=0):
    """Four points of a simulated heart: a beat whose rise is steep and whose relaxation is slow
    (not a sinusoid), its rate drifting 1.0 -> 1.2 Hz, a slow breathing baseline, each point a
    delayed, scaled copy with its own noise; 25 Hz."""
    rng = np.random.default_rng(seed)
    dt = 0.04
    t = np.arange(F) * dt
    rate = 1.0 + 0.2 * t / t[-1]
    phase = np.cumsum(rate) * dt
    def beat(ph):
        s = ph % 1.0
        return np.where(s < 0.2, np.sin(np.pi * s / 0.4) ** 2, np.exp(-(s - 0.2) / 0.25))
    pos = np.zeros((F, 4, 3))
    for m in range(4):
        b = beat(phase - 0.05 * m)
        breath = 0.8 * np.sin(2 * np.pi * 0.2 * t + 0.3 * m)
        pos[:, m] = (np.array([3.0, 1.0, 2.0]) * (1 + 0.1 * m))[None, :] * b[:, None] + breath[:, None] * [1.0, 0.2, 0.4]
        pos[:, m] += rng.normal(0, 0.03, (F, 3)) + 10.0 * m
    return t, pos


@pytest.fixture(scope="module")
def fitted():
    t, pos = _heart()
    with_direct = fit_points(t, pos, (0, 1, 2, 3), train_until_s=0.7 * t[-1], max_evaluations=40, log=lambda *a: None)
    alone = with_direct.model.replace(direct=None)
    return t, pos, with_direct.model, alone


def test_the_direct_predictions_beat_the_filter_on_a_heart_that_is_not_a_sinusoid(fitted):
    t, pos, model, alone = fitted
    steps = np.array([1, 5, 10, 20])
    scored = slice(int(0.7 * t.size) + 25, None)
    err = {}
    for name, m in (("direct", model), ("filter", alone)):
        run = run_points(m, t, pos, horizons_s=steps * 0.04)
        err[name] = np.sqrt(np.nanmean(np.sum((run.ahead_mm[:, scored] - pos[None, scored]) ** 2, axis=-1), axis=(1, 2)))
    last = np.array([np.sqrt(np.mean(np.sum((pos[scored][n:] - pos[scored][:-n]) ** 2, axis=-1))) for n in steps])
    assert np.all(err["direct"] < err["filter"]), err
    assert np.all(err["direct"] < 0.5 * last), (err, last)


def test_a_prediction_uses_no_data_after_the_frame_it_is_made_at(fitted):
    t, pos, model, _ = fitted
    k0 = 560
    other = pos.copy()
    other[k0 + 1:] += np.random.default_rng(3).normal(0, 1.0, other[k0 + 1:].shape)
    a = run_points(model, t, pos, horizons_s=(0.04, 0.4))
    b = run_points(model, t, other, horizons_s=(0.04, 0.4))
    for i, n in enumerate((1, 10)):
        np.testing.assert_array_equal(a.ahead_mm[i, :k0 + n + 1], b.ahead_mm[i, :k0 + n + 1])
    np.testing.assert_array_equal(a.posterior_mm[:k0 + 1], b.posterior_mm[:k0 + 1])


def test_the_parameters_file_gives_the_same_predictions(fitted):
    t, pos, model, _ = fitted
    again = PointModel.from_mapping(model.to_dict())
    a = run_points(model, t, pos, horizons_s=(0.04, 0.6))
    b = run_points(again, t, pos, horizons_s=(0.04, 0.6))
    np.testing.assert_array_equal(a.ahead_mm, b.ahead_mm)
    bad = model.to_dict()
    bad["direct"] = {**bad["direct"], "weights": bad["direct"]["weights"][:-1]}
    with pytest.raises(ValueError, match="direct predictors"):
        PointModel.from_mapping(bad)


def test_the_position_now_of_a_point_not_measured_follows_the_others(fitted):
    """Marker 3 never measured: its position now read from the three others with their lags (the
    points move with a phase lag), against the ground truth; better than the filter's read-out."""
    t, pos, _, _ = fitted
    res = fit_points(t, pos, (0, 1, 2), train_until_s=0.7 * t[-1], max_evaluations=40, log=lambda *a: None)
    scored = slice(int(0.7 * t.size), None)
    direct = run_points(res.model, t, pos).posterior_mm[scored, 3]
    alone = run_points(res.model.replace(direct=None), t, pos).posterior_mm[scored, 3]
    e = {n: np.sqrt(np.mean(np.sum((p - pos[scored, 3]) ** 2, axis=-1))) for n, p in (("direct", direct), ("filter", alone))}
    assert e["direct"] < e["filter"], e
