"""A load generator for the app: many websocket clients scrubbing and changing the model.

Each client speaks viser's protocol directly (msgpack messages over a websocket): it
announces a camera (viser counts a client as connected from its first camera message), then
sends frame-slider updates at ``rate_hz`` and, now and then, a model change. The app's frame
requests are timed on the server (from the request to the frame drawn, or to its being
overtaken by a newer request: scrubbing is latest-wins). Used by ``benchmarks/app_load.py``
and, briefly, by the tests.
"""

from __future__ import annotations

import random
import threading
import time
from dataclasses import dataclass, field

import numpy as np

__all__ = ["LoadReport", "run_load", "rss_mb"]


def rss_mb() -> float:
    """Resident memory of this process, MB (Linux)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


@dataclass
class LoadReport:
    clients: int
    seconds: float
    requests: int
    drawn: int
    latency_ms: list = field(repr=False, default_factory=list)
    disconnected: int = 0
    model_changes: int = 0
    rss_before_mb: float = 0.0
    rss_after_mb: float = 0.0

    def percentile(self, q: float) -> float:
        return float(np.percentile(self.latency_ms, q)) if self.latency_ms else float("nan")

    def summary(self) -> str:
        return (f"{self.clients} clients for {self.seconds:.0f} s: {self.requests} frame requests, {self.drawn} drawn "
                f"(the rest overtaken), latency p50 {self.percentile(50):.1f} ms, p99 {self.percentile(99):.1f} ms; "
                f"{self.model_changes} model changes; {self.disconnected} clients disconnected; server memory "
                f"{self.rss_before_mb:.0f} -> {self.rss_after_mb:.0f} MB")


def _timed_show(app, report: LoadReport, lock: threading.Lock):
    """Wrap ``app.show`` to time each request (request -> drawn or overtaken)."""
    original = app.show
    render = app.render_frame
    drawn = threading.local()

    def counting_render(k):
        drawn.flag = True
        return render(k)

    def show(k):
        t0 = time.perf_counter()
        drawn.flag = False
        try:
            return original(k)
        finally:
            with lock:
                report.requests += 1
                report.latency_ms.append(1e3 * (time.perf_counter() - t0))
                report.drawn += int(getattr(drawn, "flag", False))

    app.render_frame = counting_render
    app.show = show
    return original, render


def run_load(app, port: int, *, clients: int = 20, seconds: float = 60.0, rate_hz: float = 10.0,
             model_every_s: float = 10.0, seed: int = 0) -> LoadReport:
    """Drive the app at ``port`` with ``clients`` websocket clients for ``seconds``."""
    import msgspec
    import viser
    from websockets.sync.client import connect

    report = LoadReport(clients=clients, seconds=seconds, requests=0, drawn=0, rss_before_mb=rss_mb())
    lock = threading.Lock()
    original, render = _timed_show(app, report, lock)
    url = f"ws://127.0.0.1:{port}"
    proto = [f"viser-v{viser.__version__}"]
    from .viewer.patches import widget_id

    frame_id, n_id, sv_id = widget_id(app.g_frame), widget_id(app.g_N), widget_id(app.g_sigma_v_mm)
    n_frames = app.s.n_frames
    camera = {"type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.0, 0.0, 0.5], "fov": 1.0,
              "near": 0.01, "far": 100.0, "image_height": 800, "image_width": 1200, "look_at": [0.0, 0.0, 0.0],
              "up_direction": [0.0, 0.0, 1.0]}
    stop = time.perf_counter() + seconds

    def client(i: int) -> None:
        rng = random.Random(seed + i)
        try:
            with connect(url, subprotocols=proto, open_timeout=30, max_size=None) as ws:
                ws.send(msgspec.msgpack.encode(camera))
                next_model = time.perf_counter() + model_every_s * (i + 1) / clients
                while time.perf_counter() < stop:
                    ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": frame_id,
                                                    "updates": {"value": rng.randrange(n_frames)}}))
                    if time.perf_counter() > next_model:
                        next_model += model_every_s
                        uid, value = rng.choice([(n_id, rng.choice([2, 3])), (sv_id, rng.choice([0.2, 0.3, 0.4]))])
                        ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": uid,
                                                        "updates": {"value": value}}))
                        with lock:
                            report.model_changes += 1
                    t_next = time.perf_counter() + 1.0 / rate_hz
                    while time.perf_counter() < t_next:          # read what the server sends meanwhile
                        try:
                            ws.recv(timeout=max(0.001, t_next - time.perf_counter()))
                        except TimeoutError:
                            break
        except Exception:  # noqa: BLE001 - counted: a client the server dropped
            with lock:
                report.disconnected += 1

    threads = [threading.Thread(target=client, args=(i,), daemon=True) for i in range(clients)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=seconds + 60)
    app.show, app.render_frame = original, render
    report.rss_after_mb = rss_mb()
    return report
