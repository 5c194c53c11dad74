"""A live run is the whole run's estimator: its record, its predictions and ``locked`` equal
:func:`estimator.run_filter`'s over the same measurements (the reference), frame by frame, with its
decisions taken on the frame path, in a thread or in a worker process."""

import time

import numpy as np
import pytest

from app.pipeline import marker_geometry
from app.pipeline.run import tracks_measurement
from estimator import ModelParams, run_filter
from estimator.run.live import LiveFilter, lead_frames
from tests.conftest import synthetic_tracks

H = (0.0, 1 / 72, 7 / 72, 0.5)


@pytest.fixture(scope="module")
def case():
    tracks, *_ = synthetic_tracks(F=900, n=16, seed=2)       # 12.5 s: decisions at 3 s and 6 s
    geo = marker_geometry(tracks)
    cfg = geo.config(tracks_measurement(tracks, n_measurement=10), ModelParams(acquire_s=6.0, identify_mu=True))
    off = run_filter(cfg, tracks.t, geo.measured_mm, horizons_s=H)
    return cfg, tracks.t, geo.measured_mm, off


def _live(cfg, t, measured, decisions, pause=0.0):
    live = LiveFilter(cfg, H, 1 / 72, decisions=decisions, keep_record=True)
    live.ready(60)
    frames = []
    for k, tk in enumerate(t):
        frames.append(live.step(tk, lambda p, s, k=k: measured[k]))
        if pause:
            time.sleep(pause)
    run = live.filter_run()
    live.close()
    return live, frames, run


@pytest.mark.parametrize("decisions", ["inline", "thread", "process"])
def test_live_run_equals_the_whole_run(case, decisions):
    cfg, t, measured, off = case
    live, frames, run = _live(cfg, t, measured, decisions, pause=0.0 if decisions == "inline" else 0.002)
    # the record (what --out writes) is the whole run's, decisions and all
    np.testing.assert_allclose(run.states, off.states, rtol=0, atol=1e-9)
    np.testing.assert_allclose(run.ahead_mm, off.ahead_mm, rtol=0, atol=1e-9)
    assert np.array_equal(run.locked, off.locked)
    assert off.mu_identified and len(run.mu_identified) == len(off.mu_identified)
    # what was published at frame k for frame k + L is the whole run's ahead_mm there, except
    # where a decision was running beside the frame path
    pending = np.array([f.pending for f in frames])
    if decisions == "inline":
        assert not pending.any() and not live.handovers
    else:
        assert len(live.handovers) >= 2 and pending.any()
        assert all(k1 > k0 for k0, k1 in live.handovers)
    F = t.size
    for h, L in enumerate(live.leads):
        pub = np.stack([f.ahead_mm[h] for f in frames])[: F - L]
        ref = off.ahead_mm[h, L:]
        ok = ~pending[: F - L] & np.isfinite(ref).all(axis=1)
        np.testing.assert_allclose(pub[ok], ref[ok], rtol=0, atol=1e-9)
        t_target = np.array([f.t_target_s[h] for f in frames])[: F - L]
        np.testing.assert_allclose(t_target, t[L:], atol=1e-9)
    locked = np.array([f.locked for f in frames])
    assert np.array_equal(locked[~pending], off.locked[~pending])


def test_lead_frames_are_the_results_horizon_rule():
    from estimator.run.horizon import lead_source_frames

    t = np.arange(200) / 72
    for h in (0.0, 1 / 72, 0.05, 0.1, 7 / 72, 0.2, 0.5):
        L = lead_frames(h, 1 / 72)
        j = lead_source_frames(t, h)
        assert np.all(j[L:] == np.arange(200 - L)), h


def test_dropped_frames_are_stepped_over_with_their_real_time_step(case):
    cfg, t, measured, _ = case
    keep = np.ones(t.size, bool)
    keep[np.random.default_rng(0).choice(np.arange(10, 400), 40, replace=False)] = False
    live = LiveFilter(cfg, H, 1 / 72, decisions="inline", keep_record=True)
    for k in np.flatnonzero(keep[:400]):
        live.step(t[k], lambda p, s, k=k: measured[k])
    ref = run_filter(cfg, t[:400][keep[:400]], measured[:400][keep[:400]], horizons_s=H)
    np.testing.assert_allclose(live.filter_run().states, ref.states, rtol=0, atol=1e-9)


def test_bad_frames_and_options_are_refused(case):
    cfg, t, measured, _ = case
    with pytest.raises(ValueError, match="frame_interval_s"):
        LiveFilter(cfg, H, 0.0, decisions="inline")
    with pytest.raises(ValueError, match="horizons_s"):
        LiveFilter(cfg, (-0.1,), 1 / 72, decisions="inline")
    with pytest.raises(ValueError, match="decisions"):
        LiveFilter(cfg, H, 1 / 72, decisions="later")
    live = LiveFilter(cfg, H, 1 / 72, decisions="inline")
    with pytest.raises(ValueError, match="not finite"):
        live.step(float("nan"), lambda p, s: measured[0])
    with pytest.raises(ValueError, match="shape"):
        live.step(t[0], lambda p, s: measured[0][:3])
    live.step(t[0], lambda p, s: measured[0])
    with pytest.raises(ValueError, match="not after"):
        live.step(t[0], lambda p, s: measured[0])
    with pytest.raises(ValueError, match="keeps no record"):
        live.filter_run()


@pytest.mark.parametrize("decisions", ["inline", "process"])
def test_a_model_change_is_a_run_of_the_new_model_over_the_kept_frames(case, decisions):
    """After a model change, the estimator is the new model's run over the frames the window kept
    (the reference: run_filter of that model, its fundamentals the ones found, over those frames)."""
    cfg, t, measured, _ = case
    live = LiveFilter(cfg, H, 1 / 72, decisions=decisions, keep_record=True, window_s=3.0)
    live.ready(60)
    for k in range(700):
        if k == 600:
            omega = float(live.estimator.omegas[0])
            live.rebuild(cfg.replace(sigma_v_mm=2 * cfg.sigma_v_mm))
        live.step(t[k], lambda p, s, k=k: measured[k])
        if decisions != "inline":
            time.sleep(0.002)
    live.close(10)
    (first, at), = live.rebuilds
    assert 600 <= at < 700 and first < 600 and live.config.sigma_v_mm == 2 * cfg.sigma_v_mm
    new = cfg.replace(sigma_v_mm=2 * cfg.sigma_v_mm, omega=omega, acquire_s=None, identify_mu=False)
    ref = run_filter(new, t[first:700], measured[first:700], horizons_s=H)
    run = live.filter_run()
    assert run.t.size == 700 - first
    np.testing.assert_allclose(run.states, ref.states, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="keeps the markers"):
        live.rebuild(cfg.replace(measurement=tuple(cfg.measurement[:-1])))
