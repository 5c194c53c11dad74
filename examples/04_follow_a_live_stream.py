"""Follow ``membrane live``'s stream as a robot's controller would: subscribe, and for each frame
know where a point will be and how old the news is.

Each message says when its frame was captured (``t_capture_s``) and published (``t_publish_s``),
in the Unix epoch seconds of ``time.time()``; on the same machine (or with synchronised clocks)
the controller's own age of the prediction is ``time.time() - t_capture_s``. A prediction for
``t_target_s[h]`` (the recording's clock) is ``t_target_s[h] - t_s`` seconds after the capture, so a
controller that acts at wall time ``T`` interpolates between the horizons at
``t_s + (T - t_capture_s)``: it compensates its own latency instead of following where the point
was. ``locked`` false means the predictions are placeholders (do not follow them).

    membrane live REC --replay &
    python examples/04_follow_a_live_stream.py [--address tcp://127.0.0.1:5556] [--point 0] [--frames 200]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from app.live.stream import DEFAULT_ADDRESS, subscribe


def where_at(msg: dict, point: int, wall_s: float) -> np.ndarray | None:
    """The point's predicted 3-D position (mm) at wall time ``wall_s``: the message's horizons
    interpolated at the lead that instant is after the capture (None: outside them, or not locked)."""
    if not msg["locked"]:
        return None
    lead = (wall_s - msg["t_capture_s"]) + msg["t_s"]                 # on the recording's clock
    tt = np.asarray(msg["t_target_s"], float)
    pos = np.asarray(msg["position_mm"], float)[:, point]              # (H, 3)
    if not tt[0] <= lead <= tt[-1] or not np.isfinite(pos).all():
        return None
    return np.array([np.interp(lead, tt, pos[:, i]) for i in range(3)])


def main(address: str = DEFAULT_ADDRESS, point: int = 0, frames: int = 200, timeout_s: float = 10.0) -> dict:
    """Follow ``frames`` frames of the stream at ``address``: per frame the age of the news and the
    point's position now; returns the ages (s), the positions and the end message (if it came)."""
    ages, where, end = [], [], None
    for msg in subscribe(address, timeout_s=timeout_s):
        if msg["kind"] == "end":
            end = msg
            break
        now = time.time()
        ages.append(now - msg["t_capture_s"])
        p = where_at(msg, point, now)
        where.append(p)
        if len(ages) % 72 == 1:
            print(f"frame {msg['frame']:5d}: news {1e3 * ages[-1]:5.1f} ms old, {msg['dropped']} dropped, "
                  + ("not locked" if p is None else "point %d now at (%.2f, %.2f, %.2f) mm" % (point, *p)))
        if len(ages) >= frames:
            break
    if ages:
        a = 1e3 * np.asarray(ages)
        print(f"{len(a)} frames: age p50 {np.percentile(a, 50):.1f} ms, p99 {np.percentile(a, 99):.1f} ms")
    return {"ages_s": ages, "positions_mm": where, "end": end}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--address", default=DEFAULT_ADDRESS)
    ap.add_argument("--point", type=int, default=0)
    ap.add_argument("--frames", type=int, default=200)
    main(**vars(ap.parse_args()))
