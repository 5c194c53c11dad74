"""When a prediction is a forecast (locked) and the fallback when it is not (estimator.run.horizon)."""

from types import SimpleNamespace

import numpy as np

from estimator.run.horizon import LOCK_PERIODS, RunHistory, locked_frames, provisional_period, safe_ahead


def test_provisional_period_of_a_heartbeat_with_harmonics():
    t = np.arange(0, 3.2, 1 / 72)
    for f in (0.653, 1.1, 2.3):
        x = np.sin(2 * np.pi * f * t) + 0.5 * np.sin(4 * np.pi * f * t + 1) + 0.2 * np.cos(6 * np.pi * f * t)
        x += np.random.default_rng(0).normal(scale=0.05, size=t.size)
        T = provisional_period(t, x)
        assert T is not None and abs(T * f - 1) < 0.01, (f, T)
    assert provisional_period(t, np.random.default_rng(1).normal(size=t.size)) is None   # no period in noise
    assert provisional_period(t[:40], np.sin(2 * np.pi * 0.653 * t[:40])) is None          # under 1.5 periods


def _est(acquire_s=None, acquisitions=(), restarts=(), reinits=(), f=1.0):
    return RunHistory(config=SimpleNamespace(acquire_s=acquire_s, omega=2 * np.pi * f), acquired_at=tuple(acquisitions),
                      restart_times=tuple(restarts), reinit_times=tuple(reinits))


def test_locked_windows_are_the_documented_ones():
    t = np.arange(0, 20, 0.1)
    f = np.full((t.size, 1), 0.5)                               # a period of 2 s
    lock = LOCK_PERIODS * 2.0
    np.testing.assert_array_equal(locked_frames(t, _est(f=0.5), f), t >= lock - 1e-9)
    # acquired at 6 s, moving the fundamental: unlocked until 6 s + two periods
    got = locked_frames(t, _est(acquire_s=6.0, acquisitions=[6.0], restarts=[6.0]), f)
    np.testing.assert_array_equal(got, t >= 6.0 + lock - 1e-9)
    # a pause after 12 s: unlocked from the first frame after it for two periods
    got = locked_frames(t, _est(reinits=[12.0]), f)
    np.testing.assert_array_equal(got, (t >= lock - 1e-9) & ~((t > 12.0) & (t < 12.1 + lock - 1e-9)))
    # never acquired: never locked
    assert not locked_frames(t, _est(acquire_s=6.0), f).any()


def test_fallback_is_the_motion_one_period_before():
    """Predictions made from unlocked frames by a filter that has been wrong all along (99) are the
    posterior whole periods before the predicted frame (closed form for a sampled sinusoid),
    locked ones and those one frame ahead (the filter's prior) are left as they are, and before a
    period of the motion exists it is the posterior held."""
    t = np.arange(0, 10, 0.05)
    f = 1.0
    post = np.sin(2 * np.pi * f * t)[:, None] * np.array([1.0, 2.0])
    ahead = np.full((2, t.size, 2), 99.0)
    locked = t >= 6.0
    out = safe_ahead(t, ahead, post, locked, np.full((t.size, 1), f), (0.5, 0.2))
    for h, lead in enumerate((0.5, 0.2)):
        j = np.searchsorted(t, t - lead + 1e-9, side="right") - 1
        k = np.flatnonzero((j >= 0) & ~locked[np.maximum(j, 0)] & (t >= 1.0))
        np.testing.assert_allclose(out[h, k], post[k], atol=1e-9)       # one period of 1 s back: the same phase
        kept = np.flatnonzero((j >= 0) & locked[np.maximum(j, 0)])
        assert (out[h, kept] == 99.0).all()
    one_frame = safe_ahead(t, ahead[:1], post, locked, np.full((t.size, 1), f), (0.05,))
    assert (one_frame == 99.0).all()                                     # a frame ahead: the prior, kept
    # before a period of the motion exists: the posterior held
    j = np.searchsorted(t, t - 0.5 + 1e-9, side="right") - 1
    early = np.flatnonzero((j >= 0) & (t < 1.0))
    np.testing.assert_allclose(out[0, early], post[j[early]], atol=1e-12)


def test_filter_and_fallback_are_combined_by_their_past_errors():
    """Closed form: a sinusoid on a linear drift c t, so that the motion one period T before is off
    by -c T at every frame, and a filter whose predictions are off by a: once a period of
    predicted frames lies behind, the result is w (post + a) + (1 - w) (post - c T) with
    w = (c T)^2 / (a^2 + (c T)^2) (weights inverse to the past mean squared errors); a filter
    that was right all along is kept as it is."""
    t = np.arange(0, 10, 0.05)
    T, c, a = 1.0, 0.3, 0.2
    post = (np.sin(2 * np.pi * t / T) + c * t)[:, None] * np.ones(3)
    lead = 0.3
    j = np.searchsorted(t, t - lead + 1e-9, side="right") - 1
    ahead = np.where((j >= 0)[:, None], post + a, np.nan)[None]
    locked = np.zeros(t.size, bool)
    out = safe_ahead(t, ahead, post, locked, np.full((t.size, 1), 1.0 / T), (lead,))
    w = (c * T) ** 2 / (a ** 2 + (c * T) ** 2)
    k = np.flatnonzero(t >= 3 * T + lead)                 # a period scored behind, each with its fallback a period back
    np.testing.assert_allclose(out[0, k], w * (post[k] + a) + (1 - w) * (post[k] - c * T), atol=1e-9)
    right = safe_ahead(t, post[None].copy(), post, locked, np.full((t.size, 1), 1.0 / T), (lead,))
    np.testing.assert_allclose(right[0, k], post[k], atol=1e-12)
    # after a restart the filter's past is not scored: the fallback until a period of
    # predictions made since lies behind
    after = safe_ahead(t, ahead, post, locked, np.full((t.size, 1), 1.0 / T), (lead,), restart_times=(5.0,))
    fresh = np.flatnonzero((t[np.maximum(j, 0)] >= 5.0) & (t[np.maximum(j, 0)] < 5.0 + lead + 0.9 * T))
    np.testing.assert_allclose(after[0, fresh], post[fresh] - c * T, atol=1e-9)


def test_no_wild_predictions_on_perfect_tracks_without_a_frequency():
    """Perfect tracks of the simulator's FEM membrane, half hidden, no frequency given: after
    3 s no 0.5 s-ahead prediction at a held-out marker is more than 3 mm from the truth (the
    deflections reach 10 mm; before the fallback the transient after the acquisition reached 15-19 mm).
    The provisional acquisition at 3 s restarts the excitation with those 3 s re-filtered at the
    found rate: locked from two periods (LOCK_PERIODS) after the run's start, i.e. from 3.06 s."""
    from app.pipeline import run_tracks
    from estimator import PRESETS, ModelParams
    from formats import Tracks
    from simulator.simulate import build_scene, run_physics

    scene = build_scene("paper", 1)
    t = np.arange(int(12 * scene.preset.fps)) / scene.preset.fps
    fields, _ = run_physics(scene, t, progress=False)
    defl = fields @ scene.mesh.interpolation(scene.marker_xy).T.toarray()
    pos = scene.frame.to_world(np.broadcast_to(scene.marker_xy, defl.shape + (2,)), defl)
    pos[np.random.default_rng(0).uniform(size=defl.shape) < 0.5] = np.nan
    model = ModelParams(**PRESETS["default"]).replace(frequency="track", acquire_s=6.0, frame_states=True,
                                                     omega=2 * np.pi * 0.9)
    res = run_tracks(Tracks(t, pos, scene.frame), model, n_measurement=30, horizons_s=(0.5,), smooth=False).results
    held, rows = ~res.is_measurement, t >= 3.0
    err = np.abs(res.ahead_mm[0][rows][:, held] - defl[rows][:, held])
    assert np.nanmax(np.abs(defl)) > 8 and np.nanmax(err) < 3.0
    first = t[np.argmax(res.locked)]
    assert 3.0 <= first <= 2 / 0.653 + 2 / scene.preset.fps and res.locked[t >= first].all()


def test_compiled_fallback_loop_is_the_interpreted_one():
    """The fallback's loop runs compiled (numba) where numba is and as plain Python where it is
    not: both give the same predictions on a run with a re-initialisation, a restart, NaN
    measurements and a period found only from the motion (no frequency known before 4 s)."""
    from estimator.run import horizon

    if not hasattr(horizon._combine, "py_func"):
        import pytest
        pytest.fail("numba is a dependency of the project (pyproject.toml)")
    rng = np.random.default_rng(3)
    t = np.arange(0, 12, 1 / 50)
    post = np.sin(2 * np.pi * 1.2 * t)[:, None] * rng.uniform(0.5, 2, 6) + rng.normal(scale=0.05, size=(t.size, 6))
    post[rng.random(post.shape) < 0.1] = np.nan
    ahead = post[None] + rng.normal(scale=0.3, size=(3, t.size, 6))
    locked = (t > 7.0) & (t < 9.0)
    known = t >= 4.0
    omega_hz = np.full((t.size, 1), 1.2)
    args = (t, ahead, post, locked, omega_hz, (0.1, 0.3, 0.5))
    kw = {"reinit_times": (9.5,), "restart_times": (4.0,), "known": known}
    compiled = safe_ahead(*args, **kw)
    keep = horizon._combine, horizon._back_frame
    try:
        horizon._combine, horizon._back_frame = keep[0].py_func, keep[1].py_func
        interpreted = safe_ahead(*args, **kw)
    finally:
        horizon._combine, horizon._back_frame = keep
    changed = np.isfinite(compiled) & (compiled != ahead)
    assert changed.sum() > 1000                                  # the fallback acted
    np.testing.assert_allclose(compiled, interpreted, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.isnan(compiled), np.isnan(interpreted))


def test_safe_ahead_last_is_the_whole_runs_prediction_made_at_the_last_frame():
    """:func:`safe_ahead_last` from the frames up to j (and the predicted frame's time) gives what
    :func:`safe_ahead` over the whole run gives for frame j + L (the reference)."""
    from app.pipeline import marker_geometry
    from app.pipeline.run import tracks_measurement
    from common.units import period_s
    from estimator import MembraneEstimator, ModelParams, run_filter
    from estimator.run.ahead import ahead_predictions
    from estimator.run.horizon import safe_ahead_last
    from tests.conftest import synthetic_tracks

    tracks, *_ = synthetic_tracks(F=700, n=16, seed=6)
    geo = marker_geometry(tracks)
    cfg = geo.config(tracks_measurement(tracks, n_measurement=10), ModelParams(acquire_s=6.0))
    run = run_filter(cfg, tracks.t, geo.measured_mm, horizons_s=(0.2,))
    t, L = tracks.t, 15
    model = ahead_predictions(MembraneEstimator(cfg), t, run.states, (0.2,), omega_ref=run.omega_ref)[0]
    guess = period_s(cfg.omega)
    checked = 0
    for j in range(510, 680, 11):           # after the acquisitions (before them the fallback's period is the
                                            # motion's: tested through the live run, tests/estimator/run/test_live.py)
        tt = np.concatenate([t[: j + 1], t[j + 1: j + L + 1]])
        m = np.full((j + L + 1, model.shape[1]), np.nan)
        m[: j + L + 1] = model[: j + L + 1]
        post = np.vstack([run.posterior_mm[: j + 1], np.full((L, model.shape[1]), np.nan)])
        got = safe_ahead_last(tt, m, post, 0.2, 1 / 72, 1.0 / run.omega_hz[j, 0], guess, (), run.regime_starts)
        np.testing.assert_allclose(got, run.ahead_mm[0, j + L], rtol=0, atol=1e-9)
        checked += 1
    assert checked >= 10
