"""App benchmark: server-side work per frame during playback, and a model change.

    python benchmarks/app_frame.py [REC]

Targets (issue 13): at most 3 ms of server work per frame in playback, with the smooth colours and the
timeline shown, and a model change on a
20 s recording showing its new results in under 1 s. REC defaults to the sample recording.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from app.viewer import serve


def main(rec=None) -> None:
    server, app = serve(rec, port=0, block=False, log=lambda *a: None)
    s = app.s
    n = min(300, s.n_frames)
    t0 = time.perf_counter()
    for k in range(n):
        app.show(k)
    total = (time.perf_counter() - t0) / n
    app.playing = True  # as in playback: the next frames are decoded ahead in a thread
    t0 = time.perf_counter()
    for k in range(n):
        app.show(k)
        time.sleep(0.0)
    playing = (time.perf_counter() - t0) / n
    app.playing = False
    t0 = time.perf_counter()
    for k in range(n):
        s.recording.gray(k)
    decode = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    for k in range(n):
        s.frame_view(k)
    view = (time.perf_counter() - t0) / n
    print(f"{s.n_frames} frames, {s.n_markers} markers")
    print(f"server work per frame: {total * 1e3:.2f} ms scrubbing (of which PNG decoding {decode * 1e3:.2f} ms, the "
          f"session's frame view {view * 1e3:.2f} ms); {playing * 1e3:.2f} ms in playback with decoding ahead "
          "(target 3 ms)")
    times = []
    for M, N in ((2, 2), (3, 3), (2, 3)):
        t0 = time.perf_counter()
        s.set_model(s.model.replace(M=M, N=N), wait=True)
        times.append(time.perf_counter() - t0)
    dur = s.t[-1] - s.t[0]
    print(f"model change on a {dur:.1f} s recording: {np.mean(times):.3f} s mean, {max(times):.3f} s max (target 1 s)")
    server.stop()


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else None)
