"""``membrane live``: follow a stereo stream as it arrives and publish each frame's predictions.

    membrane live REC --replay [--speed 2] [--publish tcp://127.0.0.1:5556] [--out results.npz]
    membrane live TRACKS.npz --replay
    membrane live --left 0 --right 1 --calibration calibration.yaml --membrane recording.json
    membrane live --side-by-side stream.mp4 --calibration calibration.yaml --membrane recording.json

Ctrl-C and SIGTERM end the run at a frame boundary: the stream's last message says why, and
``--out`` gets the results so far (written whole). The end prints the frames, the drops and the
latency from capture to publish (p50, p99, largest).
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from pathlib import Path

from .options import plan_for
from .outputs import check_inputs_exist, check_output

__all__ = ["cmd_live", "add_live_arguments"]


def add_live_arguments(p) -> None:
    p.add_argument("input", nargs="?", help="recording directory or tracks .npz to replay (with --replay)")
    p.add_argument("--replay", action="store_true", help="replay the input at its own frame times")
    p.add_argument("--speed", type=float, default=1.0, help="replay this many times faster (default 1)")
    p.add_argument("--left", help="left camera: an OpenCV device number, video file or stream URL")
    p.add_argument("--right", help="right camera (with --left)")
    p.add_argument("--side-by-side", help="one OpenCV source whose left half is the left camera's")
    p.add_argument("--calibration", help="cameras: the stereo calibration (calibration.yaml of the spec)")
    p.add_argument("--membrane", help="cameras: a recording (folder or its recording.json) of the same set-up, "
                                      "whose 'membrane' (radius, markers, surface) describes what the cameras see")
    p.add_argument("--warm-up-s", type=float, default=1.0, help="cameras: seconds of frames the rim and the "
                                                                 "markers are found in before going live (default 1)")
    p.add_argument("--publish", default=None, help="ZeroMQ PUB address of the stream (default tcp://127.0.0.1:5556)")
    p.add_argument("--control", help="a ZeroMQ address to take model changes at (the app's sliders, "
                                      "'membrane app --live ADDR --control ADDR'; default: none)")
    p.add_argument("--out", help="results .npz of the run so far, written at its end (as run --smooth off)")
    p.add_argument("--summary", help="also write the end's summary (frames, drops, latency) as JSON here")
    p.add_argument("--queue", type=int, default=4, help="frames waiting at most; beyond, the oldest is dropped "
                                                        "(default 4: the first frames, searched with the widest "
                                                        "windows, take up to 30 ms)")
    p.add_argument("--stall-s", type=float, default=1.0, help="cameras: a source silent this long is named (1 s)")
    p.add_argument("--give-up-s", type=float, default=10.0, help="cameras: ... and after this long the run ends "
                                                                 "(10 s)")


def _stop_on_signals():
    """SIGINT and SIGTERM set a reason the loop reads at its next frame boundary; returns the
    reader and a function that restores the handlers."""
    reason = [None]
    if threading.current_thread() is not threading.main_thread():
        return (lambda: reason[0]), (lambda: None)

    def on(signum, frame):
        reason[0] = "SIGTERM" if signum == signal.SIGTERM else "SIGINT"

    old = {s: signal.signal(s, on) for s in (signal.SIGINT, signal.SIGTERM)}
    return (lambda: reason[0]), (lambda: [signal.signal(s, h) for s, h in old.items()])


def cmd_live(args) -> int:
    from ..live.stream import DEFAULT_ADDRESS, check_address

    address = check_address(args.publish or DEFAULT_ADDRESS)
    cameras = args.left is not None or args.side_by_side is not None
    if cameras == bool(args.input):
        raise ValueError("give a recording or tracks file to replay (with --replay), or cameras (--left/--right or "
                         "--side-by-side), not both")
    if args.input and not args.replay:
        raise ValueError(f"{args.input}: a file is replayed: add --replay (cameras: --left/--right)")
    if args.left is not None and (args.right is None or args.side_by_side):
        raise ValueError("--left needs --right (or one --side-by-side source)")
    if cameras and not (args.calibration and args.membrane):
        raise ValueError("cameras need --calibration (calibration.yaml) and --membrane (a recording.json)")
    if args.queue < 1:
        raise ValueError(f"--queue must be at least 1, got {args.queue}")
    check_inputs_exist(*[p for p in (args.input, args.params, args.calibration, args.membrane) if p])
    for opt in ("out", "summary"):
        if getattr(args, opt):
            check_output(getattr(args, opt), f"--{opt}", inputs=[args.input, args.params])

    from formats import load_tracks, save_results

    from ..live.loop import live_setup, run_live
    from ..live.source import FrameQueue, ReplayRecording, ReplayTracks
    from ..live.stream import Publisher
    from ..pipeline.geometry import seen_markers

    queue = FrameQueue(args.queue)
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    if cameras:
        source, input_ = _cameras(args, queue, log)
    elif Path(args.input).is_dir():
        from vision.recording import Recording

        input_ = Recording(args.input)
        source = ReplayRecording(input_, queue, speed=args.speed, log=log)
    else:
        input_ = seen_markers(load_tracks(args.input), source=args.input)
        source = ReplayTracks(input_, queue, speed=args.speed, log=log)
    plan = plan_for(args, input_)
    setup = live_setup(input_, plan, log=log)
    from ..live.stream import Control

    pub = Publisher(address)
    control = None
    if args.control:
        try:
            control = Control(args.control)
        except ValueError:
            pub.close(0)
            raise
    should_stop, restore = _stop_on_signals()
    log(f"live: publishing on {address}, {len(setup.published)} points at horizons "
        f"{', '.join(f'{h:g}' for h in plan.horizons_s)} s" + (f", replay at {args.speed:g}x" if not cameras else ""))
    time.sleep(0.3)                    # a subscriber that connects at once gets the first frame
    try:
        run = run_live(setup, source, queue, pub, horizons_s=plan.horizons_s, keep=bool(args.out),
                       should_stop=should_stop, control=control, log=log)
    finally:
        restore()
        pub.close()
        if control is not None:
            control.close()
    s = run.summary()
    lat = s["latency"]
    print(f"live: {run.frames} frames, {run.dropped} dropped ({100 * run.dropped / max(run.frames + run.dropped, 1):.2f} "
          f"%), ended: {run.reason}")
    if lat.get("n"):
        print(f"latency capture to publish: p50 {lat['p50_ms']:.2f} ms, p99 {lat['p99_ms']:.2f} ms, largest "
              f"{lat['max_ms']:.2f} ms (after the first second {lat.get('max_after_ms', float('nan')):.2f} ms)")
    for k0, k1 in run.live.handovers:
        print(f"decision at frame {k0} taken beside the frame path, handed over at frame {k1}")
    if "rss_mb_first_last_max" in s:
        a, b, c = s["rss_mb_first_last_max"]
        print(f"memory: {a:.0f} MB at the start, {b:.0f} MB at the end, largest {c:.0f} MB")
    if args.out:
        res = run.results()
        if res is None:
            print("no frame was stepped: --out not written", file=sys.stderr)
        else:
            save_results(args.out, res)
            print(f"wrote {args.out}")
    if args.summary:
        from formats.npz import write_text_atomic

        write_text_atomic(args.summary, json.dumps(s, indent=1, allow_nan=False, default=float))
    if run.reason in ("SIGINT", "SIGTERM"):
        print(f"membrane live: {'interrupted' if run.reason == 'SIGINT' else 'terminated (SIGTERM)'}; the results "
              "so far written", file=sys.stderr)
        return 130 if run.reason == "SIGINT" else 143
    return 1 if run.reason.startswith("error") or "failed" in run.reason else 0


def _cameras(args, queue, log):
    """The camera source and the frames of its warm-up (the rim and markers are found in them)."""
    from formats.calibration import load_calibration
    from formats.recording import read_recording_meta

    from ..live.source import CameraFrames, Cameras, Grabbed

    cal = load_calibration(args.calibration)
    where = Path(args.membrane)
    meta = read_recording_meta(where.parent if where.is_file() else where)
    src = Cameras(args.left if args.side_by_side is None else args.side_by_side,
                  None if args.side_by_side is not None else args.right, queue, stall_s=args.stall_s,
                  give_up_s=args.give_up_s, log=log)
    frames, t_end = [], time.monotonic() + args.warm_up_s
    while time.monotonic() < t_end or len(frames) < 2:
        pair = src.read()
        if pair is None:
            if time.monotonic() > t_end + args.give_up_s:
                raise ValueError(f"no frame from the cameras in {args.warm_up_s + args.give_up_s:g} s")
            time.sleep(0.01)
            continue
        frames.append(Grabbed(len(frames), time.monotonic(), time.time(), left=pair[0], right=pair[1]))
    t0 = frames[0].t
    frames = [Grabbed(f.index, f.t - t0, f.t_capture_s, f.left, f.right) for f in frames]
    return src, CameraFrames(frames, meta, cal)
