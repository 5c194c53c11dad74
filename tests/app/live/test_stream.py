"""The live stream over ZeroMQ: addresses checked, strict JSON (NaN as null), a subscriber that
reads nothing never slows the publisher, and the latency summary against numpy's percentiles."""

import threading
import time

import numpy as np
import orjson
import pytest
import zmq

from app.live.stream import Publisher, check_address, latency_summary, subscribe


def test_addresses():
    assert check_address("tcp://127.0.0.1:5556") == "tcp://127.0.0.1:5556"
    assert check_address("ipc:///tmp/x") == "ipc:///tmp/x"
    for bad in ("127.0.0.1:5556", "tcp://host", "tcp://h:0", "tcp://h:70000", "udp://h:1", "ipc://"):
        with pytest.raises(ValueError, match="expected tcp://HOST:PORT"):
            check_address(bad)


def test_a_message_reaches_a_subscriber_as_strict_json(tmp_path):
    addr = f"ipc://{tmp_path}/s"
    pub = Publisher(addr)
    got = []

    def listen():
        for m in subscribe(addr, timeout_s=5.0):
            got.append(m)

    th = threading.Thread(target=listen)
    th.start()
    time.sleep(0.3)                                 # (a SUB that joins late misses what was sent before)
    pub.send({"kind": "frame", "x": np.array([1.5, np.nan, np.inf]), "k": np.int64(3)})
    pub.send({"kind": "end", "reason": "test"})
    th.join(5.0)
    pub.close()
    assert got[0]["x"] == [1.5, None, None] and got[0]["k"] == 3
    assert got[1]["reason"] == "test" and all(isinstance(m["t_receive_s"], float) for m in got)


def test_a_subscriber_that_reads_nothing_never_slows_the_publisher(tmp_path):
    addr = f"ipc://{tmp_path}/slow"
    pub = Publisher(addr, hwm=8)
    ctx = zmq.Context.instance()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.setsockopt(zmq.RCVHWM, 8)
    sub.connect(addr)
    time.sleep(0.2)
    payload = {"kind": "frame", "position_mm": np.zeros((3, 40, 3))}
    t0 = time.perf_counter()
    for _ in range(20_000):
        pub.send(payload)
    took = time.perf_counter() - t0
    n = 0
    while sub.poll(100):
        orjson.loads(sub.recv())
        n += 1
    sub.close()
    pub.close(0)
    assert pub.sent == 20_000 and n < 1000          # the rest dropped for it, none waited for
    assert took < 20.0


def test_a_silent_address_times_out_with_its_name():
    with pytest.raises(TimeoutError, match="tcp://127.0.0.1:5599"):
        next(subscribe("tcp://127.0.0.1:5599", timeout_s=0.2))


def test_a_taken_address_is_refused(tmp_path):
    addr = f"ipc://{tmp_path}/taken"
    a = Publisher(addr)
    try:
        b = Publisher("tcp://127.0.0.1:5598")
        with pytest.raises(ValueError, match="cannot bind"):
            Publisher("tcp://127.0.0.1:5598")
        b.close(0)
    finally:
        a.close(0)


def test_latency_summary_is_numpys_percentiles():
    rng = np.random.default_rng(0)
    lat = rng.gamma(2.0, 0.002, 500)
    t = np.arange(500) / 72
    s = latency_summary(lat, skip_until_s=1.0, t=t)
    assert s["n"] == 500
    assert s["p50_ms"] == pytest.approx(1e3 * np.percentile(lat, 50))
    assert s["p99_ms"] == pytest.approx(1e3 * np.percentile(lat, 99))
    assert s["max_ms"] == pytest.approx(1e3 * lat.max())
    assert s["max_after_ms"] == pytest.approx(1e3 * lat[t >= 1.0].max())
    assert latency_summary([]) == {"n": 0}


def test_model_changes_are_checked():
    from app.live.stream import model_changes

    assert model_changes({"set": {"mu": 1500, "sigma_theta": 0}}) == {"mu": 1500.0, "sigma_theta": 0.0}
    for bad, said in (({"set": {"M": 3}}, "cannot be changed live"), ({"set": {"mu": float("nan")}}, "finite"),
                      ({"set": {"mu": -1}}, "finite number > 0"), ({"set": {"sigma_w": True}}, "finite"),
                      ({"set": {}}, "a control request is"), ({"other": 1}, "a control request is"),
                      ({"error": "a control message that is not a JSON object"}, "not a JSON object")):
        with pytest.raises(ValueError, match=said):
            model_changes(bad)


def test_the_control_channel_keeps_the_newest_request_and_names_a_broken_one(tmp_path):
    from app.live.stream import Control, send_control

    addr = f"ipc://{tmp_path}/c"
    c = Control(addr)
    try:
        assert c.poll() is None
        send_control(addr, {"mu": 1.0})
        send_control(addr, {"mu": 2.0})
        time.sleep(0.2)
        assert c.poll() == {"set": {"mu": 2.0}} and c.poll() is None
        s = zmq.Context.instance().socket(zmq.PUSH)
        s.connect(addr)
        s.send(b"[1, 2")
        time.sleep(0.2)
        s.close(0)
        assert "not a JSON object" in c.poll()["error"]
    finally:
        c.close()
