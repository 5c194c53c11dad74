"""The live stream: one JSON message per frame on a ZeroMQ PUB socket (docs/formats.md, "The live
stream"), and a subscriber for it.

A PUB socket never waits for its subscribers: a slow one loses messages beyond its queue
(``hwm``), a vanished one costs nothing, so neither slows the frame path::

    pub = Publisher("tcp://127.0.0.1:5556")
    pub.send(message)
    for msg in subscribe("tcp://127.0.0.1:5556", timeout_s=5.0):
        msg["position_mm"], msg["t_capture_s"]
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import orjson
import zmq

__all__ = ["FORMAT", "VERSION", "DEFAULT_ADDRESS", "Publisher", "subscribe", "finite_lists", "check_address",
           "latency_summary", "Control", "send_control", "MODEL_KEYS", "model_changes", "collect"]

#: The model parameters a live run's control channel changes (the app's sliders).
MODEL_KEYS = ("mu", "d", "rho", "sigma_w", "sigma_v_mm", "sigma_theta")

FORMAT, VERSION = "membrane-live", 1
DEFAULT_ADDRESS = "tcp://127.0.0.1:5556"


def check_address(address: str) -> str:
    """A ZeroMQ endpoint ``tcp://HOST:PORT`` or ``ipc://PATH``, else a ValueError naming it."""
    a = str(address)
    if a.startswith("ipc://") and len(a) > 6:
        return a
    if a.startswith("tcp://"):
        host, _, port = a[6:].rpartition(":")
        if host and port.isdigit() and 0 < int(port) < 65536:
            return a
    raise ValueError(f"--publish {address!r}: expected tcp://HOST:PORT (port 1..65535) or ipc://PATH")


def finite_lists(a):
    """``a`` as a float64 array for the stream (orjson writes it as nested lists, NaN and
    infinities as null: strict JSON)."""
    return np.ascontiguousarray(a, dtype=np.float64)


class Publisher:
    """A ZeroMQ PUB socket bound at ``address``; :meth:`send` never blocks (beyond ``hwm`` waiting
    messages per subscriber, new ones are dropped for that subscriber)."""

    def __init__(self, address: str = DEFAULT_ADDRESS, *, hwm: int = 64):
        self._zmq = zmq
        self.address = check_address(address)
        self.ctx = zmq.Context.instance()
        self.sock = self.ctx.socket(zmq.PUB)
        self.sock.setsockopt(zmq.SNDHWM, int(hwm))
        self.sock.setsockopt(zmq.LINGER, 0)
        try:
            self.sock.bind(self.address)
        except zmq.ZMQError as e:
            self.sock.close()
            raise ValueError(f"--publish {address}: cannot bind: {e}") from None
        self.sent = 0

    def send(self, message: dict) -> None:
        data = orjson.dumps(message, option=orjson.OPT_SERIALIZE_NUMPY)
        try:
            self.sock.send(data, flags=self._zmq.NOBLOCK)
            self.sent += 1
        except self._zmq.Again:                   # (PUB drops rather than blocks; kept for other socket types)
            pass

    def close(self, linger_s: float = 1.0) -> None:
        """Close, giving the last messages ``linger_s`` to leave."""
        self.sock.setsockopt(self._zmq.LINGER, int(1000 * linger_s))
        self.sock.close()


class Control:
    """A live run's control channel: a ZeroMQ PULL socket bound at ``address``, read without
    waiting at each frame boundary (:meth:`poll`: one request or None). A request is a JSON
    object ``{"set": {"mu": 1500.0, ...}}`` (:data:`MODEL_KEYS`)."""

    def __init__(self, address: str):
        self.address = check_address(address)
        self.sock = zmq.Context.instance().socket(zmq.PULL)
        self.sock.setsockopt(zmq.RCVHWM, 16)
        self.sock.setsockopt(zmq.LINGER, 0)
        try:
            self.sock.bind(self.address)
        except zmq.ZMQError as e:
            self.sock.close()
            raise ValueError(f"--control {address}: cannot bind: {e}") from None

    def poll(self):
        """The newest waiting request (older ones are superseded), None where none; a request that
        is not a JSON object comes back as ``{"error": ...}``."""
        got = None
        while True:
            try:
                raw = self.sock.recv(flags=zmq.NOBLOCK)
            except zmq.Again:
                return got
            try:
                got = orjson.loads(raw)
                if not isinstance(got, dict):
                    raise ValueError("not a JSON object")
            except ValueError as e:
                got = {"error": f"a control message that is not a JSON object ({e})"}

    def close(self) -> None:
        self.sock.close()


def send_control(address: str, changes: dict, *, timeout_s: float = 2.0) -> None:
    """Ask the live run whose control channel is at ``address`` to change its model."""
    sock = zmq.Context.instance().socket(zmq.PUSH)
    sock.setsockopt(zmq.LINGER, int(1000 * timeout_s))
    sock.setsockopt(zmq.SNDTIMEO, int(1000 * timeout_s))
    try:
        sock.connect(check_address(address))
        sock.send(orjson.dumps({"set": changes}))
    except zmq.Again:
        raise TimeoutError(f"the live run's control channel {address} did not take the request in {timeout_s:g} s")
    finally:
        sock.close()


def model_changes(request: dict) -> dict:
    """The model changes of a control request, checked: known keys, finite positive numbers
    (``sigma_theta`` may be 0); else a ValueError naming what is wrong."""
    if "error" in request:
        raise ValueError(request["error"])
    changes = request.get("set")
    if not isinstance(changes, dict) or not changes:
        raise ValueError(f"a control request is {{\"set\": {{name: value}}}}, got {str(request)[:200]}")
    out = {}
    for k, v in changes.items():
        if k not in MODEL_KEYS:
            raise ValueError(f"{k!r} cannot be changed live (these can: {', '.join(MODEL_KEYS)})")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or (
                v == 0 and k != "sigma_theta"):
            raise ValueError(f"{k} = {v!r}: expected a finite number > 0" + (" (or 0)" if k == "sigma_theta" else ""))
        out[k] = float(v)
    return out


def subscribe(address: str, *, timeout_s: float = 10.0, until_end: bool = True):
    """Messages of the live stream at ``address`` as dicts, until an ``end`` message (included)
    or ``timeout_s`` without any (then a TimeoutError naming the address)."""
    check_address(address)
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.SUB)
    sock.setsockopt(zmq.SUBSCRIBE, b"")
    sock.setsockopt(zmq.RCVHWM, 100_000)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(address)
    poller = zmq.Poller()
    poller.register(sock, zmq.POLLIN)
    try:
        while True:
            if not poller.poll(int(1000 * timeout_s)):
                raise TimeoutError(f"no message from {address} in {timeout_s:g} s")
            msg = orjson.loads(sock.recv())
            msg["t_receive_s"] = time.time()
            yield msg
            if until_end and msg.get("kind") == "end":
                return
    finally:
        sock.close()


def collect(address: str, *, timeout_s: float = 120.0) -> tuple[list, threading.Thread]:
    """Subscribe to ``address`` in a thread (started here) that appends each message to the list
    it returns, until an ``end`` message or ``timeout_s`` without any: ``(messages, thread)``."""
    messages: list = []
    started = threading.Event()

    def listen():
        started.set()
        try:
            for m in subscribe(address, timeout_s=timeout_s):
                messages.append(m)
        except TimeoutError:
            pass

    th = threading.Thread(target=listen, name="membrane-live-collect", daemon=True)
    th.start()
    started.wait()
    return messages, th


def latency_summary(latencies_s, *, skip_until_s=None, t=None) -> dict:
    """p50, p99 and the largest of latencies (s) in ms, and the largest after ``skip_until_s`` of
    the frame times ``t``."""
    lat = np.asarray(latencies_s, float) * 1e3
    if not lat.size:
        return {"n": 0}
    out = {"n": int(lat.size), "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
           "max_ms": float(lat.max())}
    if skip_until_s is not None and t is not None:
        later = lat[np.asarray(t, float) >= skip_until_s]
        out["max_after_ms"] = float(later.max()) if later.size else math.nan
    return out
