"""One client floods the app, another asks for frames: how long the second waits.

Client A sends model changes (the mu, d and sigma_v sliders, N and the seed) and Frame values at
``--rate`` messages a second for ``--seconds``, then leaves. Client B connects from the start and
asks for a new frame every ``--every`` seconds, during the flood and for ``--after`` seconds after
it, and times each request until the server's answer reaches it (the panel's "frame **k**" line).
It also checks that once A has left nothing of A's is applied any more: B's last Frame stays, and
the model settles within a second.

    python benchmarks/app_flood.py [RECORDING] [--rate 180] [--seconds 10]

Prints the delays of B's frames (median, 95th percentile and largest, during and after the
flood), the time the server kept working for A after A left, and whether B's frame was kept.
Target (issue 43): B's frames within 1 s, during the flood and after it.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import viser
import zstandard
from websockets.sync.client import connect

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.viewer.patches import widget_id  # noqa: E402
from benchmarks.browser_probes import free_port  # noqa: E402


def _decode(raw: bytes) -> list[dict]:
    """The messages of one frame of viser's wire format (zstd-compressed msgpack first)."""
    n_inner = int.from_bytes(raw[0:8], "little")
    n_comp = int.from_bytes(raw[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(raw[16:16 + n_comp], max_output_size=n_inner)
    return list(msgspec.msgpack.decode(inner).get("messages", ()))


#: What a browser sends first: viser counts a client as connected (and runs its callbacks) from its
#: first camera message on.
HELLO = msgspec.msgpack.encode({"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0),
                                "position": (0.0, 0.0, -300.0), "fov": 1.0, "near": 0.01, "far": 1000.0,
                                "image_height": 600, "image_width": 800, "look_at": (0.0, 0.0, 0.0),
                                "up_direction": (0.0, -1.0, 0.0)})


def open_client(url: str):
    """A websocket client viser counts as connected (it has sent its camera)."""
    ws = connect(url, subprotocols=[f"viser-v{viser.__version__}"], open_timeout=10, max_size=None)
    ws.send(HELLO)
    return ws


def _update(uuid: str, value) -> bytes:
    return msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}})


def flood(url: str, uuids: dict, n_frames: int, *, rate: float, seconds: float, seed: int = 0,
          with_frames: bool = False) -> dict:
    """Client A (run in its own process, so that it keeps its rate whatever the server does):
    ``rate`` messages a second for ``seconds``, then it leaves."""
    rng = np.random.default_rng(seed)
    widgets = [("mu", lambda: float(rng.uniform(300, 3000))), ("d", lambda: float(rng.uniform(0, 1))),
               ("sigma_v", lambda: float(rng.uniform(0.05, 1))), ("N", lambda: int(rng.integers(0, 3))),
               ("seed", lambda: int(rng.integers(0, 100)))]
    if with_frames:
        widgets.append(("frame", lambda: int(rng.integers(0, n_frames))))
    sent = 0
    with open_client(url) as ws:
        t0 = time.perf_counter()
        while (now := time.perf_counter() - t0) < seconds:
            name, value = widgets[sent % len(widgets)]
            ws.send(_update(uuids[name], value()))
            sent += 1
            time.sleep(max(0.0, sent / rate - (time.perf_counter() - t0)))
    return {"sent": sent, "seconds": now}


def _flood_process(queue, *args, **kwargs) -> None:
    queue.put(flood(*args, **kwargs))


def ask_frames(url: str, app, *, until: threading.Event, after_s: float, every_s: float, log: list,
               any_frame: bool = False) -> None:
    """Client B: a new frame every ``every_s``; each request's delay appended to ``log`` as
    (time sent, delay or None when unanswered within 10 s, during the flood). ``any_frame``: a
    frame drawn after the request answers it (A scrubs too, and the frame is shared: A's newer
    request rightly overtakes B's)."""
    rng = np.random.default_rng(1)
    F = app.s.n_frames
    end = None
    with open_client(url) as ws:
        while True:
            if end is None and until.is_set():
                end = time.perf_counter() + after_s
            if end is not None and time.perf_counter() > end:
                break
            during = not until.is_set()
            k = int(rng.integers(0, F))
            while k == app.frame:
                k = int(rng.integers(0, F))
            want = "frame **" if any_frame else f"frame **{k}** of"
            t_sent = time.perf_counter()
            ws.send(_update(widget_id(app.g_frame), k))
            got = None
            while time.perf_counter() - t_sent < 10.0 and got is None:
                try:
                    raw = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                for m in _decode(raw) if isinstance(raw, bytes) else ():
                    content = (m.get("updates") or {}).get("_markdown") if isinstance(m, dict) else None
                    if isinstance(content, str) and content.startswith(want):
                        got = time.perf_counter() - t_sent
            log.append((t_sent, got, during))
            time.sleep(max(0.0, every_s - (time.perf_counter() - t_sent)))


def _stats(delays: list) -> str:
    answered = [d for d in delays if d is not None]
    lost = len(delays) - len(answered)
    if not answered:
        return f"{len(delays)} requests, none answered within 10 s"
    a = np.array(answered)
    return (f"{len(delays)} requests: median {np.median(a):.3f} s, 95 % {np.percentile(a, 95):.3f} s, "
            f"largest {a.max():.3f} s" + (f", {lost} unanswered within 10 s" if lost else ""))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", nargs="?", help="a recording (default: a 3 s paper simulation, made here)")
    ap.add_argument("--rate", type=float, default=180.0)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--after", type=float, default=12.0)
    ap.add_argument("--every", type=float, default=0.5)
    ap.add_argument("--with-frames", action="store_true",
                    help="A sends Frame values too (then a frame B asked for may be overtaken by A's, rightly: "
                         "any frame drawn after B's request answers it)")
    ap.add_argument("--json", help="write the numbers here too")
    a = ap.parse_args(argv)

    from app.viewer import serve

    tmp = tempfile.TemporaryDirectory()
    rec = a.recording
    if rec is None:
        from simulator import simulate_recording

        rec = Path(tmp.name) / "rec"
        simulate_recording(rec, preset_name="paper", seconds=3.0, seed=3, workers=2, progress=False)
    port = free_port()
    server, app = serve(rec, port=port, block=False, log=lambda *x: None, export_root=Path(tmp.name) / "exports")
    url = f"ws://127.0.0.1:{port}"
    try:
        t0 = time.time()
        while app.s.busy and time.time() - t0 < 60:
            time.sleep(0.1)
        done = threading.Event()
        log: list = []
        b = threading.Thread(target=ask_frames, args=(url, app),
                             kwargs=dict(until=done, after_s=a.after, every_s=a.every, log=log, any_frame=a.with_frames))
        b.start()
        time.sleep(1.0)
        uuids = {"mu": app.g_mu, "d": app.g_damping, "sigma_v": app.g_sigma_v_mm, "N": app.g_N, "seed": app.g_seed,
                 "frame": app.g_frame}
        uuids = {k: widget_id(h) for k, h in uuids.items()}
        ctx = multiprocessing.get_context("spawn")
        queue = ctx.Queue()
        proc = ctx.Process(target=_flood_process, args=(queue, url, uuids, app.s.n_frames),
                           kwargs=dict(rate=a.rate, seconds=a.seconds, with_frames=a.with_frames))
        proc.start()
        sent = queue.get(timeout=a.seconds + 60)
        proc.join()
        left = time.perf_counter()
        done.set()
        # the server's work for A after A left: until the session is idle and no generation moves
        gen, quiet_since = app.s.generation, time.perf_counter()
        while time.perf_counter() - left < a.after:
            if app.s.generation != gen or app.s.busy:
                gen, quiet_since = app.s.generation, time.perf_counter()
            time.sleep(0.05)
        b.join()
        busy_after = max(0.0, quiet_since - left)
        during = [d for _, d, dur in log if dur]
        after = [d for _, d, dur in log if not dur]
        last_asked = app.g_frame.value
        model, _ = app.panel_model()
        agree = all(abs(getattr(model, k) - getattr(app.s.model, k)) <= 1e-9 * max(1.0, abs(getattr(model, k)))
                    for k in ("mu", "d", "sigma_v_mm", "N")) and app.s.selection.seed == int(app.g_seed.value)
        res = {"rate": a.rate, "seconds": a.seconds, "sent": sent["sent"],
               "during": during, "after": after, "busy_after_s": busy_after,
               "b_frame_kept": bool(app.frame == last_asked), "panel_is_model": bool(agree)}
        print(f"client A sent {sent['sent']} messages in {sent['seconds']:.1f} s ({sent['sent'] / sent['seconds']:.0f}/s)")
        print(f"client B during the flood: {_stats(during)}")
        print(f"client B after the flood:  {_stats(after)}")
        print(f"the server worked for A {busy_after:.2f} s after A left; B's last frame shown: {res['b_frame_kept']}; "
              f"the panel shows the model that runs: {res['panel_is_model']}")
        if a.json:
            Path(a.json).write_text(json.dumps(res, indent=1, allow_nan=False, default=lambda v: None))
        worst = max([d if d is not None else np.inf for d in during + after] or [np.inf])
        print(f"target: every frame of B within 1 s -> {'met' if worst <= 1.0 else 'NOT met'} (largest {worst:.3f} s)")
        return 0
    finally:
        server.stop()
        tmp.cleanup()


if __name__ == "__main__":
    raise SystemExit(main())
