"""``membrane app``, ``export`` and ``sweep``."""

from __future__ import annotations

import argparse
import errno
import ipaddress
import math
import os
import socket
import sys
import time
from pathlib import Path

from common.progress import Progress  # the commands' progress report (a tqdm bar, or a line every 10 s)

from .options import plan_for, point_params
from .outputs import EXPORT_FILES, check_inputs_exist, check_output, check_replaceable, folder_written_whole


def _check_port(args) -> None:
    """The app's address refused now (taken, not this machine's) rather than after the work, with a
    warning where it listens beyond this machine."""
    try:
        infos = socket.getaddrinfo(args.host, args.port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as e:
        raise ValueError(f"--host {args.host!r}: not an address of this machine ({e})") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as probe:   # refused now, not after the tracking
        try:
            probe.bind(addr)
        except OSError as e:
            why = ("another program serves on that port? choose --port" if e.errno == errno.EADDRINUSE else
                   "not an address of this machine" if e.errno == errno.EADDRNOTAVAIL else "")
            raise ValueError(f"cannot serve at {args.host}:{args.port}: {e.strerror or e}" + (f" ({why})" if why else
                                                                                                 "")) from None

    try:
        loopback = ipaddress.ip_address(addr[0]).is_loopback
    except ValueError:
        loopback = False
    if not loopback:
        print(f"warning: --host {args.host} listens on {addr[0]}, not only this machine: anyone who can reach "
              "it on the network can open the app, change the shared model and write exports on this server. Use the default "
              "127.0.0.1 (and an SSH tunnel) unless that is what you want.", file=sys.stderr)


def _app_live(args) -> int:
    """``membrane app --live ADDR [--control ADDR]``: the app following a live run."""
    from ..live.stream import check_address

    if args.recording:
        raise ValueError("--live follows a live run: give no recording beside it")
    check_address(args.live)
    if args.control:
        check_address(args.control)
    from ..viewer.live import serve_live

    _check_port(args)
    serve_live(args.live, control=args.control, host=args.host, port=args.port)
    return 0


def cmd_app(args) -> int:
    if getattr(args, "live", None):
        return _app_live(args)
    if getattr(args, "control", None):
        raise ValueError("--control is for following a live run (with --live ADDR)")
    check_inputs_exist(args.recording)

    from ..viewer import serve

    _check_port(args)
    path, model, n_meas = app_model(args)
    save_dir = None
    if args.save_dir:
        if Path(args.save_dir).exists() and not Path(args.save_dir).is_dir():
            raise ValueError(f"--save-dir {args.save_dir}: is a file, not a folder (the panel's 'Save model' writes "
                             "fitted.json into it)")
        check_output(Path(args.save_dir) / "fitted.json", "--save-dir", inputs=[path, args.params])
        save_dir = Path(args.save_dir)
    from ..session import Selection

    serve(path, host=args.host, port=args.port, model=model, save_dir=save_dir,
          selection=Selection(n_measurement=n_meas, seed=args.seed), b_points=point_params(args), b_source=args.params)
    return 0


def app_model(args):
    """The app's input and model: the same model options, ``--params`` and policies as ``membrane run``.
    A point model's ``--params`` (``membrane fit --model points``) is B (:func:`cmd_app`); the
    membrane model to tune beside it is then the input's default."""
    from formats import load_tracks
    from vision.recording import Recording

    from ..pipeline.geometry import seen_markers
    from ..sample import ensure_sample_recording

    if args.measurement_markers:
        raise ValueError("--measurement-markers: the app chooses measurement markers at random (--n-measurement, "
                         "--seed; the panel changes them)")
    if point_params(args) is not None:     # refuses the membrane model's options beside it
        args = argparse.Namespace(**{**vars(args), "params": None})
    path = Path(args.recording) if args.recording is not None else ensure_sample_recording()
    if not path.exists():
        raise ValueError(f"{path}: no such recording directory or tracks file")
    source = Recording(path) if path.is_dir() else seen_markers(load_tracks(path), source=path)
    plan = plan_for(args, source, few_markers=True)
    return path, plan.model, plan.n_measurement


def cmd_export(args) -> int:
    check_inputs_exist(args.recording)

    from ..export import export_playback
    from ..session import Session

    check_output(args.out, "--out", inputs=[args.recording], folder=True)
    check_replaceable(args.out, "--out", EXPORT_FILES)
    if Path(args.recording).resolve() in Path(args.out).resolve().parents:
        raise ValueError(f"--out {args.out} lies inside the recording {args.recording}: choose a folder outside it "
                         "(a recording is other people's data; nothing is written into it)")
    if args.every < 1:
        raise ValueError(f"--every must be >= 1, got {args.every}")
    if not (math.isfinite(args.exaggerate) and 1.0 <= args.exaggerate <= 50.0):
        raise ValueError(f"--exaggerate must be in [1, 50], got {args.exaggerate}")
    if args.seconds is not None and not (math.isfinite(args.seconds) and args.seconds > 0):
        raise ValueError(f"--seconds must be > 0, got {args.seconds}")
    from ..session import COLOR_BY

    if args.color_by not in COLOR_BY:
        raise ValueError(f"--color-by must be one of {', '.join(COLOR_BY)}, got {args.color_by!r}")
    session = Session(args.recording, log=print)
    with folder_written_whole(args.out, "--out", ours=EXPORT_FILES) as tmp:
        out = export_playback(session, tmp, every=args.every, seconds=args.seconds, images=args.images,
                              color_by=args.color_by, exaggerate=args.exaggerate, progress=Progress("export"))
    p = {k: Path(args.out) / Path(v).name for k, v in out["paths"].items()}
    print(f"{out['frames']} frames ({out['bytes'] / 1e6:.1f} MB): wrote {p['viser']}, {p['html']} (opens offline) "
          f"and {p['viewer']} (viewer.html?playbackPath=membrane.viser over HTTP)")
    return 0


#: The most LocalCluster workers a sweep starts per core.
MAX_WORKERS_PER_CORE = 4


def cmd_sweep(args) -> int:
    from ..sweep import read_spec, run_sweep, write_sweep_report, write_tables

    cores = os.cpu_count() or 1
    if args.workers is not None and args.workers > MAX_WORKERS_PER_CORE * cores:
        raise ValueError(f"--workers {args.workers}: at most {MAX_WORKERS_PER_CORE} x the {cores} cores of this machine "
                         f"({MAX_WORKERS_PER_CORE * cores}); each worker is a process of about 150 MB and the tasks "
                         "are CPU-bound (give --scheduler for a larger cluster)")
    if args.workers is not None and args.scheduler:
        raise ValueError("--workers sizes the local cluster; with --scheduler the cluster is the scheduler's")
    spec = read_spec(args.spec, max_tasks=args.max_tasks)    # every check before any task
    check_output(args.out, "--out", inputs=list(map(str, spec.inputs)) + [args.spec], folder=True)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows = run_sweep(spec, args.out, scheduler=args.scheduler, n_workers=args.workers, progress=Progress("sweep"))
    csv_path, parquet_path = write_tables(rows, args.out)
    report = write_sweep_report(rows, spec, args.out)
    print(f"{len(rows)} rows in {time.perf_counter() - t0:.1f} s; wrote {csv_path}"
          + (f", {parquet_path}" if parquet_path else " (no pyarrow: no Parquet)") + f" and {report}")
    return 0
