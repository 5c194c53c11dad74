"""The live loop over a replayed tracks file: every message as docs/formats.md says, the results so
far equal ``membrane run --smooth off``'s (the reference, app.pipeline.run.run_tracks), the 3-D
covariance in closed form, and a stop at a frame boundary."""

import numpy as np
import pytest

from app.live.loop import live_setup, run_live
from app.live.source import FrameQueue, ReplayTracks
from app.pipeline.plan import InputFacts, RunOptions, resolve_plan
from app.pipeline.run import run_tracks
from tests.conftest import synthetic_tracks

KEYS = {"format", "version", "kind", "frame", "step", "t_s", "t_capture_s", "t_publish_s", "locked", "pending",
        "dropped", "horizons_s", "t_target_s", "points", "point_xy_mm", "position_mm", "position_cov_mm2",
        "deflection_mm", "deflection_std_mm", "measured", "rejected", "tracking_rejected", "n_measurement", "model"}


class Collect:
    def __init__(self):
        self.messages = []

    def send(self, m):
        self.messages.append(m)


@pytest.fixture(scope="module")
def tracks():
    return synthetic_tracks(F=330, n=16, seed=8)[0]


def test_the_results_so_far_are_the_whole_runs(tracks):
    plan = resolve_plan(RunOptions(), InputFacts.of(tracks, None))
    setup = live_setup(tracks, plan)
    q = FrameQueue(100_000)
    pub = Collect()
    run = run_live(setup, ReplayTracks(tracks, q, speed=4.0), q, pub, horizons_s=plan.horizons_s, keep=True,
                   decisions="thread")
    assert run.reason == "end of recording" and run.frames == tracks.t.size and run.dropped == 0
    ref = run_tracks(tracks, plan.model, horizons_s=plan.horizons_s, smooth=False, **plan.selection).results
    got = run.results()
    for key in ("prior_mm", "posterior_mm", "ahead_mm", "position_ahead_mm", "prior_std_mm", "measured_mm"):
        np.testing.assert_allclose(getattr(got, key), getattr(ref, key), rtol=0, atol=1e-9, err_msg=key)
    assert np.array_equal(got.locked, ref.locked)
    frames, end = pub.messages[:-1], pub.messages[-1]
    assert end["kind"] == "end" and end["reason"] == "end of recording" and end["frames"] == run.frames
    assert [m["frame"] for m in frames] == list(range(tracks.t.size))
    H, P = len(plan.horizons_s), tracks.n_markers
    for m in frames[::37]:
        assert set(m) == KEYS and m["format"] == "membrane-live" and m["version"] == 1
        pos, cov = np.array(m["position_mm"], float), np.array(m["position_cov_mm2"], float)
        assert pos.shape == (H, P, 3) and cov.shape == (H, P, 3, 3)
        assert m["t_publish_s"] >= m["t_capture_s"]
        # the membrane model moves a point along the normal only: covariance sigma^2 n n^T + sigma_v^2 (I - n n^T)
        n = setup.frame.normal
        std = np.array(m["deflection_std_mm"], float)
        want = std[..., None, None] ** 2 * np.outer(n, n) + setup.config.sigma_v_mm ** 2 * (np.eye(3) - np.outer(n, n))
        np.testing.assert_allclose(cov, want, atol=1e-12)
        rest = setup.frame.to_world(setup.xy_mm)
        np.testing.assert_allclose(pos, rest + np.array(m["deflection_mm"])[..., None] * n, atol=1e-9)
    # published at frame k for frame k + L: the results' position_ahead_mm there, where no decision was pending
    T = ref.t
    for m in frames:
        if m["pending"]:
            continue
        for h, tt in enumerate(m["t_target_s"]):
            k = int(np.searchsorted(T, tt - 1e-6))
            if k < T.size and abs(T[k] - tt) < 1e-6 and np.isfinite(ref.position_ahead_mm[h, k]).all():
                np.testing.assert_allclose(m["position_mm"][h], ref.position_ahead_mm[h, k], atol=1e-9)


def test_a_stop_ends_at_a_frame_boundary_with_its_reason(tracks):
    plan = resolve_plan(RunOptions(), InputFacts.of(tracks, None))
    setup = live_setup(tracks, plan)
    q = FrameQueue(4)
    pub = Collect()
    calls = [0]

    def should_stop():
        calls[0] += 1
        return "SIGTERM" if calls[0] > 40 else None

    run = run_live(setup, ReplayTracks(tracks, q, speed=1.0), q, pub, horizons_s=(0.1,), keep=True,
                   should_stop=should_stop, decisions="inline")
    assert run.reason == "SIGTERM" and 0 < run.frames <= 40
    assert pub.messages[-1]["kind"] == "end" and pub.messages[-1]["reason"] == "SIGTERM"
    res = run.results()
    assert res.t.size == run.frames and np.isfinite(res.prior_mm).any()


def test_a_model_change_on_the_control_channel_is_taken_at_a_frame_boundary(tracks, tmp_path):
    from app.live.stream import Control, send_control

    plan = resolve_plan(RunOptions(), InputFacts.of(tracks, None))
    setup = live_setup(tracks, plan)
    q = FrameQueue(100_000)
    pub = Collect()
    addr = f"ipc://{tmp_path}/control"
    control = Control(addr)
    sent = []

    def should_stop():           # the requests go out while the replay runs
        n = sum(m.get("kind") == "frame" for m in pub.messages)
        if n == 60 and "bad" not in sent:
            send_control(addr, {"gate": 2.0})
            sent.append("bad")
        if n == 120 and "good" not in sent:
            send_control(addr, {"sigma_v_mm": 0.37})
            sent.append("good")
        return None

    run = run_live(setup, ReplayTracks(tracks, q, speed=3.0), q, pub, horizons_s=(0.1,), should_stop=should_stop,
                   control=control, decisions="thread", keep=True)
    control.close()
    notices = [m["text"] for m in pub.messages if m["kind"] == "notice"]
    assert any("refused" in n and "'gate' cannot be changed live" in n for n in notices)
    assert any(n.startswith("model change asked: sigma_v_mm = 0.37") for n in notices)
    assert any(n.startswith("model changed at frame") for n in notices)
    frames = [m for m in pub.messages if m["kind"] == "frame"]
    sv = [m["model"]["sigma_v_mm"] for m in frames]
    assert sv[0] == setup.config.sigma_v_mm and sv[-1] == 0.37
    switch = sv.index(0.37)
    assert 120 <= switch < len(frames) and all(v == 0.37 for v in sv[switch:])
    assert len(run.live.rebuilds) == 1
    res = run.results()                               # the new model's run, from the first frame it re-ran
    first = run.live.rebuilds[0][0]
    assert res.t.size == tracks.t.size - first and res.measured_mm.shape == (res.t.size, tracks.n_markers)
    np.testing.assert_array_equal(res.t, tracks.t[first:])


def test_points_of_interest_are_placed_as_the_whole_run_places_them(tracks):
    """At the end of a live run, its points of interest are placed where the whole run's
    :func:`app.pipeline.surfaces.placed_points` puts them (the reference), and their read-out follows."""
    from app.live.loop import place_points
    from app.pipeline.geometry import reported_frame
    from formats import Tracks

    P = 3
    extra = dict(tracks.extra, is_point_of_interest=np.arange(tracks.n_markers) < P)
    poi_tracks = Tracks(tracks.t, tracks.position_mm, tracks.frame, extra)
    plan = resolve_plan(RunOptions(), InputFacts.of(poi_tracks, None))
    setup = live_setup(poi_tracks, plan)
    assert setup.n_poi == P and setup.config.frame_states and list(setup.published) == [0, 1, 2]
    q = FrameQueue(100_000)
    run = run_live(setup, ReplayTracks(poi_tracks, q, speed=4.0), q, Collect(), horizons_s=plan.horizons_s,
                   keep=True, decisions="inline")
    live = run.live
    assert place_points(setup, live)
    ref = run_tracks(poi_tracks, plan.model, horizons_s=plan.horizons_s, smooth=False, **plan.selection)
    geo_xy = setup.xy_mm
    new, _, _ = reported_frame(ref.filter, setup.frame, geo_xy)     # what placed_points moves them by
    want_xy = setup.frame.to_membrane(new.to_world(geo_xy[:P]))[0]
    np.testing.assert_allclose(setup.placed_xy[:P], want_xy, atol=1e-9)
    np.testing.assert_array_equal(setup.placed_xy[P:], geo_xy[P:])
    live.step(tracks.t[-1] + 1 / 72, lambda p, s: np.full(tracks.n_markers, np.nan))     # taken at the boundary
    np.testing.assert_allclose(live.config.marker_r_mm[:P], np.hypot(*want_xy.T), atol=1e-9)
