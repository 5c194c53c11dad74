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
import time

import numpy as np
import orjson
import zmq

__all__ = ["FORMAT", "VERSION", "DEFAULT_ADDRESS", "Publisher", "subscribe", "finite_lists", "check_address",
           "latency_summary"]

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
