"""The ``membrane`` command's parser: one subcommand per job, each calling its module's ``cmd_*``."""

from __future__ import annotations

import argparse

from ..pipeline.plan import DEFAULT_SKIP_S
from .data import cmd_calibrate, cmd_simulate, cmd_track
from .fit import cmd_fit
from .live import add_live_arguments, cmd_live
from .options import (
    add_model_options,
    add_vision_options,
    float_list,
    free_list,
    on_off,
    port_number,
    positive_int,
    seed_value,
)
from .run import cmd_evaluate, cmd_run
from .serve import cmd_app, cmd_export, cmd_sweep


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="membrane", description="Model-based motion estimation of elastic surfaces")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the estimator over a tracks file or a recording and write results")
    run.add_argument("input", help="tracks .npz or recording directory (spec: shared/spec/recording-format.md)")
    run.add_argument("--out", required=True, help="results .npz to write")
    run.add_argument("--tracks-out", help="with a recording: also write the measured tracks here")
    run.add_argument("--smooth", type=on_off, default=True, help="also the RTS-smoothed deflection from all frames "
                                                                  "(smoothed_mm; on|off, default on)")
    add_model_options(run)
    run.set_defaults(func=cmd_run)

    from simulator import SIM_PRESETS

    sim = sub.add_parser("simulate", help="generate a synthetic stereo recording with ground truth")
    sim.add_argument("--preset", default="paper", choices=sorted(SIM_PRESETS))
    sim.add_argument("--out", required=True, help="recording directory to create")
    sim.add_argument("--seconds", type=float, default=20.0)
    sim.add_argument("--seed", type=seed_value, default=0)
    sim.add_argument("--workers", type=int, default=2, help="render processes")
    sim.set_defaults(func=cmd_simulate)

    cal = sub.add_parser("calibrate", help="stereo calibration from the recording's chessboard pairs")
    cal.add_argument("recording")
    cal.add_argument("--out", help="calibration file to write (default: the recording's calibration.yaml)")
    cal.add_argument("--force", action="store_true", help="replace an existing file")
    cal.set_defaults(func=cmd_calibrate)

    trk = sub.add_parser("track", help="vision only: 3-D marker tracks of a recording")
    trk.add_argument("recording")
    trk.add_argument("--out", required=True, help="tracks .npz to write")
    add_vision_options(trk)
    trk.set_defaults(func=cmd_track)

    ev = sub.add_parser("evaluate", help="the paper's table and figures, against baselines")
    ev.add_argument("input", help="results .npz, or tracks .npz or a recording directory (run, then evaluate)")
    ev.add_argument("--truth", help="truth.npz of the recording the results come from")
    ev.add_argument("--report", required=True, help="directory for report.md, metrics.json and figures")
    ev.add_argument("--skip", type=float, default=DEFAULT_SKIP_S, help="start-up not scored, s")
    ev.add_argument("--point", type=int, help="marker shown in the deflection figure (default: a held-out one)")
    ev.add_argument("--smooth", type=on_off, default=True, help="smooth the run too (the 'smoothed' row; on|off)")
    add_model_options(ev)
    ev.set_defaults(func=cmd_evaluate)

    ft = sub.add_parser("fit", help="fit the model to tracks or a recording by maximum likelihood")
    ft.add_argument("input", help="tracks .npz or recording directory")
    ft.add_argument("--params-out", required=True, help="JSON file of the fitted parameters (what --params reads)")
    ft.add_argument("--free", type=free_list, help="parameters to fit, e.g. mu,d,sigma_w,sigma_v_mm,sigma_theta,omega "
                                                    "(default those, radius_margin without a rim)")
    ft.add_argument("--train-until", type=float, help="fit on the frames before this time, s (the rest: held out)")
    ft.add_argument("--select-order", action="store_true", help="first choose M, N, N_TP, N_TR, N_TE and the "
                                                                "excitation shapes by BIC")
    ft.add_argument("--max-evaluations", type=positive_int, default=400,
                    help="likelihood evaluations per local search")
    ft.add_argument("--objective", choices=("innovations", "held-out-markers", "ahead"), default=None,
                    help="membrane model: maximise the innovation log-likelihood (maximum likelihood, default), or "
                         "the predictive density of measurement markers left out in turn (cross-validation over "
                         "markers: better for vision tracks, whose markers have errors of their own; slower). Point "
                         "model: 'ahead' (default), the 3-D error of predictions at --fit-horizons on the last 30 %% "
                         "of the training span, or 'innovations'")
    ft.add_argument("--model", choices=("auto", "membrane", "points"), default="auto",
                    help="the membrane model (normal deflection; Bessel modes inside a rim), or the point model (3-D "
                         "positions; a data-driven basis; for points without a rim); auto: points for tracks without "
                         "a membrane frame")
    ft.add_argument("--fit-horizons", type=float_list, help="horizons of the 'ahead' objective, s (default: one "
                                                             "frame and 0.4 s)")
    ft.add_argument("--direct", type=on_off, default=True,
                    help="point model: also its direct predictions at each lead (a filter, a ridge and a kernel "
                         "regression on the filtered trajectory, combined with weights chosen on the held-back "
                         "span; on|off, default on)")
    add_model_options(ft)
    ft.set_defaults(func=cmd_fit)

    sw = sub.add_parser("sweep", help="many inputs x many model settings on Dask: one table, a report")
    sw.add_argument("spec", help="the sweep's TOML spec (inputs, [grid], [random], horizons_s, [fit]; see "
                                 "app/sweep/__init__.py)")
    sw.add_argument("--out", required=True, help="folder for results.parquet, results.csv, report.md and the cache")
    sw.add_argument("--scheduler", help="address of an existing Dask scheduler (default: a LocalCluster)")
    sw.add_argument("--workers", type=positive_int, help="LocalCluster worker processes (default: one per core)")
    sw.add_argument("--max-tasks", type=positive_int, default=10_000,
                    help="refuse a sweep of more tasks than this before any work (default 10,000)")
    sw.set_defaults(func=cmd_sweep)

    ex = sub.add_parser("export", help="the playback of a recording as a viser scene file and a static HTML viewer")
    ex.add_argument("recording", help="recording directory")
    ex.add_argument("--out", required=True, help="folder for membrane.viser, index.html and viewer.html")
    ex.add_argument("--every", type=int, default=1, help="record every N-th frame (default 1)")
    ex.add_argument("--seconds", type=float, help="only the first S seconds")
    ex.add_argument("--images", type=on_off, default=False, help="the cameras' images on their frusta (default off)")
    ex.add_argument("--color-by", default="deflection", help="deflection or std (default deflection)")
    ex.add_argument("--exaggerate", type=float, default=1.0, help="deflection exaggeration, 1..50 (default 1)")
    ex.set_defaults(func=cmd_export)

    lv = sub.add_parser("live", help="follow a stereo stream (or a replayed recording) as it arrives; publish each "
                                     "frame's predictions on ZeroMQ")
    add_live_arguments(lv)
    add_model_options(lv)
    lv.set_defaults(func=cmd_live)

    ap = sub.add_parser("app", help="the web app: play back a recording or tracks, inspect tracking, tune the model")
    ap.add_argument("recording", nargs="?", help="recording directory or tracks .npz (default: the sample recording)")
    ap.add_argument("--port", type=port_number, default=8080, help="TCP port, 1..65535 (default 8080)")
    ap.add_argument("--host", default="127.0.0.1", help="address to listen on (default: this machine only)")
    ap.add_argument("--live", help="follow a live run instead: the ZeroMQ address 'membrane live' publishes on "
                                   "(e.g. tcp://127.0.0.1:5556)")
    ap.add_argument("--control", help="with --live: the run's control address ('membrane live --control'); the "
                                      "model's sliders then ask the run to change its model")
    ap.add_argument("--save-dir", help="folder where the panel's 'Save model' writes fitted.json (the parameters "
                                       "file that run --params reads); default: no saving")
    add_model_options(ap)
    ap.set_defaults(func=cmd_app)
    return parser
