"""The live sources: frames at their due times through a bounded queue that drops the oldest and
counts, and cameras through OpenCV (a video file written with OpenCV stands in for one)."""

import threading
import time

import cv2
import numpy as np
import pytest

from app.live.source import Cameras, Ended, FrameQueue, Grabbed, ReplayTracks
from tests.conftest import synthetic_tracks


def test_a_full_queue_drops_the_oldest_and_counts():
    q = FrameQueue(2)
    for k in range(5):
        q.put(Grabbed(k, k / 72, 0.0))
    assert q.dropped == 3 and list(q.dropped_indices) == [0, 1, 2] and len(q) == 2
    assert [q.get(0).index, q.get(0).index] == [3, 4]
    assert q.get(0.01) is None                       # nothing waiting, not ended: None after the timeout
    q.end(Ended("end of recording"))
    assert q.get(0.01) == Ended("end of recording")
    with pytest.raises(ValueError, match="at least one"):
        FrameQueue(0)


def test_a_waiting_get_wakes_at_a_put():
    q = FrameQueue(1)
    threading.Timer(0.05, lambda: q.put(Grabbed(7, 0.1, 1.0))).start()
    t0 = time.monotonic()
    g = q.get(5.0)
    assert g.index == 7 and time.monotonic() - t0 < 2.0


def test_a_replay_delivers_each_frame_when_it_is_due():
    tracks, *_ = synthetic_tracks(F=40, n=6)
    q = FrameQueue(100)
    src = ReplayTracks(tracks, q, speed=2.0)
    t0 = time.time()
    src.start()
    got, arrived = [], []
    while True:
        g = q.get(5.0)
        if isinstance(g, Ended):
            break
        got.append(g)
        arrived.append(time.time())
    assert g.reason == "end of recording" and q.dropped == 0
    assert [g.index for g in got] == list(range(40))
    cap = np.array([g.t_capture_s for g in got])
    np.testing.assert_allclose(cap - cap[0], (tracks.t - tracks.t[0]) / 2.0, atol=1e-6)   # stamped when due
    assert abs(cap[0] - t0) < 1.0
    assert np.all(np.array(arrived) >= cap - 1e-3)                  # delivered no earlier than due
    np.testing.assert_array_equal(got[5].positions_mm, tracks.position_mm[5])
    with pytest.raises(ValueError, match="--speed"):
        ReplayTracks(tracks, q, speed=0.0)


def test_a_stopped_replay_ends_at_once():
    tracks, *_ = synthetic_tracks(F=4000, n=6)
    q = FrameQueue(2)
    src = ReplayTracks(tracks, q)
    src.start()
    time.sleep(0.1)
    src.stop()
    src.join(2.0)
    assert not src.is_alive()
    while not isinstance(g := q.get(1.0), Ended):
        pass
    assert g.reason == "stopped"


def test_cameras_from_a_side_by_side_video(tmp_path):
    path = tmp_path / "sbs.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (64, 24))
    for k in range(12):
        img = np.zeros((24, 64, 3), np.uint8)
        img[:, :32] = 40 + 10 * k                    # left half and right half differ
        img[:, 32:] = 200
        w.write(img)
    w.release()
    q = FrameQueue(100)
    cams = Cameras(str(path), None, q)
    cams.start()
    frames = []
    while not isinstance(g := q.get(5.0), Ended):
        frames.append(g)
    assert len(frames) == 12 and g.reason == f"end of video: {str(path)!r}"
    assert frames[0].left.shape == (24, 32) and frames[0].right.shape == (24, 32)
    assert abs(float(frames[3].left.mean()) - 70) < 8 and abs(float(frames[3].right.mean()) - 200) < 8
    assert np.all(np.diff([f.t for f in frames]) >= 0)
    with pytest.raises(ValueError, match="cannot be opened"):
        Cameras(str(tmp_path / "missing.avi"), None, q)


class _Flaky:
    """A capture that delivers frames, goes silent (a camera unplugged), and comes back."""

    plan = [True] * 5 + [False] * 8 + [True] * 5 + [False] * 10_000      # (a failed grab: about 20 ms)

    def __init__(self):
        self.i = 0

    def grab(self):
        time.sleep(0.01)
        ok = self.plan[min(_Flaky.shared, len(self.plan) - 1)]
        _Flaky.shared += 1
        return ok

    def retrieve(self):
        return True, np.full((8, 8), 100, np.uint8)

    def release(self):
        pass


def test_a_camera_that_stops_is_named_goes_on_when_it_returns_and_ends_cleanly():
    _Flaky.shared = 0
    q = FrameQueue(100)
    said = []
    cams = Cameras("cam-left", "cam-right", q, stall_s=0.1, give_up_s=0.5, log=said.append,
                   opener=lambda d: _Flaky())
    cams.start()
    frames = []
    while not isinstance(g := q.get(5.0), Ended):
        frames.append(g)
    assert 4 <= len(frames) <= 6                   # the two grabs of a pair share the plan: before and after
    assert any("no frame for" in m and "'cam-left' and 'cam-right'" in m for m in said)
    assert any("frames are back" in m for m in said)
    assert g.reason.startswith("camera stopped: no frame for") and not g.error
