"""``membrane live`` with a real subscriber: the command in a subprocess, its stream read over
ZeroMQ and checked against the spec (docs/formats.md), the frame order, the latencies it carries,
the drops counted when the replay is too fast, SIGTERM, and the same answer as ``membrane run
--smooth off`` (the reference)."""

import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from app.live.stream import collect
from formats import load_results, save_tracks
from tests.conftest import synthetic_tracks

CLI = [sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())"]
KEYS = {"format", "version", "kind", "frame", "step", "t_s", "t_capture_s", "t_publish_s", "locked", "pending",
        "dropped", "horizons_s", "t_target_s", "points", "point_xy_mm", "position_mm", "position_cov_mm2",
        "deflection_mm", "deflection_std_mm", "measured", "rejected", "tracking_rejected", "n_measurement", "model"}


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _live(args, *, kill_after=None, timeout=240):
    """Run ``membrane live ARGS`` while subscribed; its messages, return code and output."""
    addr = f"tcp://127.0.0.1:{_port()}"
    msgs, th = collect(addr, timeout_s=timeout)
    proc = subprocess.Popen(CLI + ["live", *map(str, args), "--publish", addr], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    if kill_after is not None:
        t0 = time.monotonic()
        while not any(m.get("kind") == "frame" for m in msgs) and time.monotonic() - t0 < 120:
            time.sleep(0.05)
        time.sleep(kill_after)
        proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=timeout)
    th.join(10)
    return msgs, proc.returncode, out, err


@pytest.fixture(scope="module")
def tracks_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("live") / "tracks.npz"
    save_tracks(path, synthetic_tracks(F=576, n=16, seed=9)[0])       # 8 s at 72 fps
    return path


def _check_spec(frames, horizons):
    for m in frames:
        assert set(m) - {"t_receive_s"} == KEYS, set(m) ^ KEYS
        assert m["format"] == "membrane-live" and m["version"] == 1 and m["kind"] == "frame"
        H, P = len(horizons), len(m["points"])
        assert np.array(m["position_mm"], float).shape == (H, P, 3)
        assert np.array(m["position_cov_mm2"], float).shape == (H, P, 3, 3)
        assert np.array(m["deflection_mm"], float).shape == (H, P)
        assert len(m["t_target_s"]) == H and all(tt >= m["t_s"] + h - 1e-9 for tt, h in zip(m["t_target_s"], horizons))
        assert isinstance(m["locked"], bool) and isinstance(m["dropped"], int)
        assert m["t_capture_s"] <= m["t_publish_s"] <= m["t_receive_s"] + 1e-3


def test_a_subscriber_follows_a_replay_and_sigterm_ends_it_with_the_results_so_far(tracks_file, tmp_path,
                                                                                  validate_format):
    out, summary = tmp_path / "live.npz", tmp_path / "summary.json"
    msgs, rc, stdout, err = _live([tracks_file, "--replay", "--out", out, "--summary", summary,
                                   "--horizons", "0.05,0.1"], kill_after=3.0)
    assert rc == 143, err
    frames = [m for m in msgs if m["kind"] == "frame"]
    end = msgs[-1]
    assert end["kind"] == "end" and end["reason"] == "SIGTERM"
    assert 100 < len(frames) < 576                      # stopped part-way (3 s of 8)
    _check_spec(frames, [0.05, 0.1])
    idx = [m["frame"] for m in frames]
    assert idx == sorted(idx) and len(set(idx)) == len(idx)
    lat = np.array([m["t_publish_s"] - m["t_capture_s"] for m in frames])
    assert np.isfinite(lat).all() and (lat >= 0).all()
    # what the command reports is what its messages carry
    assert end["frames"] == len(frames) == end["latency_ms"]["n"]
    assert end["latency_ms"]["p50_ms"] == pytest.approx(1e3 * np.percentile(lat, 50), rel=1e-6)
    assert end["latency_ms"]["max_ms"] == pytest.approx(1e3 * lat.max(), rel=1e-6)
    assert "latency capture to publish" in stdout and "terminated" in err
    validate_format(out)
    res = load_results(out)
    assert res.t.size == len(frames) and summary.is_file()


def test_a_replay_too_fast_for_the_frame_path_drops_and_counts(tracks_file):
    msgs, rc, stdout, err = _live([tracks_file, "--replay", "--speed", "40", "--queue", "1"])
    assert rc == 0, err
    frames = [m for m in msgs if m["kind"] == "frame"]
    end = msgs[-1]
    assert end["reason"] == "end of recording"
    assert end["dropped"] > 0 and end["dropped"] + end["frames"] == 576
    assert len(frames) == end["frames"]                  # the subscriber got every published one
    idx = [m["frame"] for m in frames]
    assert idx == sorted(idx) and idx[-1] == 575
    assert [m["dropped"] for m in frames] == sorted(m["dropped"] for m in frames)
    assert f"{end['dropped']} dropped" in stdout


def test_a_recording_replayed_live_is_membrane_run(short_recording, tmp_path):
    live_out, off_out = tmp_path / "live.npz", tmp_path / "off.npz"
    msgs, rc, _, err = _live([short_recording, "--replay", "--out", live_out, "--queue", "1000"])   # none dropped
    assert rc == 0, err
    r = subprocess.run(CLI + ["run", str(short_recording), "--out", str(off_out), "--smooth", "off"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    live, off = load_results(live_out), load_results(off_out)
    frames = [m for m in msgs if m["kind"] == "frame"]
    assert len(frames) == off.t.size and msgs[-1]["dropped"] == 0
    for key in ("prior_mm", "posterior_mm", "position_ahead_mm", "measured_mm"):
        np.testing.assert_allclose(getattr(live, key), getattr(off, key), rtol=0, atol=1e-9, err_msg=key)
    checked = 0
    for m in frames:
        for h, tt in enumerate(m["t_target_s"]):
            k = int(np.searchsorted(off.t, tt - 1e-6))
            if k < off.t.size and abs(off.t[k] - tt) < 1e-6 and np.isfinite(off.position_ahead_mm[h, k]).all():
                np.testing.assert_allclose(np.array(m["position_mm"][h]), off.position_ahead_mm[h, k, m["points"]],
                                           rtol=0, atol=1e-9)
                checked += 1
    assert checked > 100


@pytest.mark.parametrize("args, said", [
    ([], "give a recording or tracks file"),
    (["{tracks}"], "add --replay"),
    (["{tracks}", "--replay", "--publish", "localhost:1"], "expected tcp://HOST:PORT"),
    (["{tracks}", "--replay", "--queue", "0"], "--queue must be at least 1"),
    (["--left", "0"], "--left needs --right"),
    (["--left", "0", "--right", "1"], "cameras need --calibration"),
    (["{missing}", "--replay"], "no such file or folder"),
])
def test_bad_invocations_are_refused_with_a_clear_error(args, said, tracks_file, tmp_path):
    args = [a.format(tracks=tracks_file, missing=tmp_path / "none.npz") for a in args]
    r = subprocess.run(CLI + ["live", *args], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and said in r.stderr, r.stderr
