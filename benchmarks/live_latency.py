"""Latency of ``membrane live``: replay a recording, subscribe over ZeroMQ, measure.

Starts ``membrane live INPUT --replay --speed S`` in a subprocess, subscribes to its stream like a
controller would, and reports the latency from capture to publish (the message's own times) and to
receipt (the subscriber's clock, the same machine), p50 / p99 / largest, the largest after the
first second, the frames dropped, the live process's resident memory over time (sampled from
/proc), and the frames whose predictions were made while a decision ran beside the frame path.
With ``--compare``, the published predictions are checked against ``membrane run INPUT --smooth
off`` at the frames they predict (the same estimator: equal to round-off where nothing was dropped
and no decision was pending)::

    python benchmarks/live_latency.py REC [REC ...] --speeds 1 2 --compare
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from app.live.stream import collect
from formats import load_results

PORT = 5571


def _rss_sampler(pid: int, out: list, stop: threading.Event) -> None:
    while not stop.is_set():
        try:
            with open(f"/proc/{pid}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        out.append((time.time(), int(line.split()[1]) / 1024.0))
        except OSError:
            return
        stop.wait(0.5)


def replay(inp: str, speed: float, *, port: int = PORT, extra=()) -> dict:
    """One replay: its messages, the live process's summary lines and memory samples."""
    addr = f"tcp://127.0.0.1:{port}"
    cmd = [sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())", "live", inp, "--replay",
           "--speed", str(speed), "--publish", addr, *extra]
    msgs, th = collect(addr, timeout_s=120.0)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rss: list = []
    stop = threading.Event()
    sampler = threading.Thread(target=_rss_sampler, args=(proc.pid, rss, stop), daemon=True)
    sampler.start()
    out, err = proc.communicate(timeout=1800)
    stop.set()
    th.join(timeout=10)
    return {"messages": msgs, "stdout": out, "stderr": err, "rc": proc.returncode, "rss": rss}


def report(name: str, speed: float, r: dict) -> dict:
    frames = [m for m in r["messages"] if m.get("kind") == "frame"]
    end = [m for m in r["messages"] if m.get("kind") == "end"]
    if not frames:
        print(f"{name} {speed}x: no frame received (rc {r['rc']}): {r['stderr'][-500:]}")
        return {}
    t = np.array([m["t_s"] for m in frames])
    cap = np.array([m["t_capture_s"] for m in frames])
    pub = np.array([m["t_publish_s"] for m in frames]) - cap
    rcv = np.array([m["t_receive_s"] for m in frames]) - cap
    idx = np.array([m["frame"] for m in frames])
    pending = np.array([m["pending"] for m in frames])
    later = t >= t[0] + 1.0
    dropped = end[0]["dropped"] if end else frames[-1]["dropped"]
    total = int(idx.max()) + 1
    rss = np.array([m for _, m in r["rss"]]) if r["rss"] else np.array([np.nan])
    row = dict(name=name, speed=speed, received=len(frames), dropped=dropped, total=total,
               p50=1e3 * np.median(pub), p99=1e3 * np.percentile(pub, 99), max=1e3 * pub.max(),
               max_after=1e3 * pub[later].max() if later.any() else np.nan, over_50_after=int((pub[later] > 0.05).sum()),
               rcv_p50=1e3 * np.median(rcv), rcv_p99=1e3 * np.percentile(rcv, 99), pending=int(pending.sum()),
               rss_first=float(rss[0]), rss_last=float(rss[-1]), rss_max=float(np.nanmax(rss)),
               in_order=bool(np.all(np.diff(idx) > 0)), end=end[0]["reason"] if end else None)
    worst = np.argsort(pub)[-3:][::-1]
    print(f"{name} {speed:g}x: {len(frames)} of {total} frames published, {dropped} dropped "
          f"({100 * dropped / total:.2f} %); capture->publish p50 {row['p50']:.2f} p99 {row['p99']:.2f} max "
          f"{row['max']:.1f} ms (after 1 s: max {row['max_after']:.1f}, {row['over_50_after']} over 50 ms); "
          f"->receipt p50 {row['rcv_p50']:.2f} p99 {row['rcv_p99']:.2f} ms; {row['pending']} frames pending; "
          f"memory {row['rss_first']:.0f} -> {row['rss_last']:.0f} MB (max {row['rss_max']:.0f}); in order "
          f"{row['in_order']}; end: {row['end']}; worst frames " + ", ".join(f"{idx[w]} ({1e3 * pub[w]:.1f} ms"
                                                                              f"{' pending' if pending[w] else ''})"
                                                                              for w in worst))
    r["frames"] = frames
    return row


def compare(inp: str, frames: list, tmp: Path) -> dict:
    """The published predictions against ``membrane run INPUT --smooth off`` at the frames they predict."""
    out = tmp / "offline.npz"
    subprocess.run([sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())", "run", inp,
                    "--out", str(out), "--smooth", "off"], check=True, capture_output=True)
    res = load_results(out)
    T = res.t
    worst, worst_pending = 0.0, 0.0
    n = 0
    for m in frames:
        pts = np.array(m["points"])
        for h, tt in enumerate(m["t_target_s"]):
            k = int(np.searchsorted(T, tt - 1e-6))
            if k >= T.size or abs(T[k] - tt) > 1e-6:
                continue
            off = res.position_ahead_mm[h, k, pts]
            if not np.isfinite(off).all():
                continue
            d = float(np.max(np.abs(np.array(m["position_mm"][h], float) - off)))
            if m["pending"]:
                worst_pending = max(worst_pending, d)
            else:
                worst = max(worst, d)
                n += 1
    print(f"  vs membrane run --smooth off: largest difference {worst:.3g} mm over {n} predictions not pending; "
          f"{worst_pending:.3g} mm where a decision was pending")
    return dict(max_diff=worst, max_diff_pending=worst_pending)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("inputs", nargs="+")
    ap.add_argument("--speeds", type=float, nargs="+", default=[1.0, 2.0])
    ap.add_argument("--compare", action="store_true")
    args = ap.parse_args()
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    with tempfile.TemporaryDirectory() as tmp:
        for inp in args.inputs:
            for s in args.speeds:
                r = replay(inp, s)
                report(Path(inp).name, s, r)
                if args.compare and s == args.speeds[0] and r.get("frames"):
                    if r["frames"][-1]["dropped"]:
                        print("  (frames were dropped: not the same run as membrane run's; not compared)")
                    else:
                        compare(inp, r["frames"], Path(tmp))


if __name__ == "__main__":
    main()
