"""``membrane run`` and ``membrane evaluate``."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from common.progress import Progress  # the commands' progress report (a tqdm bar, or a line every 10 s)

from ..pipeline.plan import DEFAULT_HORIZONS_S
from .options import plan_for, point_params
from .outputs import REPORT_FILES, check_inputs_exist, check_output, check_replaceable, folder_written_whole


def cmd_run(args) -> int:
    check_inputs_exist(args.input, args.params)

    from formats import load_tracks, save_results, save_tracks
    from vision.recording import Recording

    from ..pipeline.geometry import seen_markers
    from ..pipeline.run import run_plan  # the runs' modules loaded before the clock starts (start-up)

    check_output(args.out, "--out", inputs=[args.input, args.params])
    if args.tracks_out:
        check_output(args.tracks_out, "--tracks-out", inputs=[args.input, args.params])
        if Path(args.tracks_out).resolve() == Path(args.out).resolve():
            raise ValueError(f"--tracks-out and --out are the same file {args.out}")
        if not Path(args.input).is_dir():
            raise ValueError("--tracks-out is for recordings (the input is already tracks)")
    t0 = time.perf_counter()
    points = point_params(args)
    if points is not None:
        return _run_points(args, points, t0)
    source = Recording(args.input) if Path(args.input).is_dir() else seen_markers(load_tracks(args.input),
                                                                                   source=args.input)
    run = run_plan(plan_for(args, source), source, progress=Progress("run"))
    n_frames, duration = source.n_frames, source.t[-1] - source.t[0]
    elapsed = time.perf_counter() - t0
    results = run.results
    save_results(args.out, results)
    if args.tracks_out:                                   # after the results: a failure here keeps them
        save_tracks(args.tracks_out, run.tracks)
    n_used = results.used.sum(axis=1)
    n = results.is_measurement.size
    print(f"{args.input}: {n_frames} frames, {n} markers ({int(results.is_measurement.sum())} measurement, "
          f"{int((~results.is_measurement).sum())} held out), {n_used.mean():.1f} measurements used per frame on average")
    from ..pipeline import run_warnings

    for w in run_warnings(results):
        print(f"warning: {w}", file=sys.stderr)
    for k, tk, reason in run.filter.health_events[:10]:
        print(f"warning: the filter diverged at frame {k} (t = {tk:.3f} s): {reason}"
              + (" (re-initialised)" if run.config.on_divergence == "reset" else
                 "; --on-divergence reset re-initialises it, stop ends the run"), file=sys.stderr)
    if len(run.filter.health_events) > 10:
        print(f"warning: ... {len(run.filter.health_events) - 10} more diverged episodes (the results' 'health')",
              file=sys.stderr)
    if run.filter.gaps:
        print(f"{len(run.filter.gaps)} pause(s) longer than max_gap_s = {run.config.max_gap_s:g} s (after t = "
              + ", ".join(f"{g:.3f}" for g in run.filter.gaps[:5]) + (" ..." if len(run.filter.gaps) > 5 else "")
              + " s): the filter started afresh after each, and nothing is predicted across them")
    for tk, mu0, mu, switched in run.filter.mu_identified:
        print(f"mu at t = {tk:.2f} s, from the acquisition span: " + (
            "not identified (its likelihood's maximum at the search's bound), the model's kept" if mu is None else
            f"{mu:.4g} (the model's {mu0:.4g}): " + ("the model from there on (the results' mu_identified)" if switched
                                                     else "within 10 %, or without the evidence to switch, kept")))
    if results.locked is not None and not results.locked.all():
        un = ~results.locked
        dt = float(np.median(np.diff(results.t))) if results.t.size > 1 else 0.0
        print(f"not locked for {un.sum() * dt:.1f} s of {duration:.1f} s (last at t = {results.t[un][-1]:.2f} s): the "
              "frequencies were being found or the oscillators learnt; predictions ahead made there are the motion one "
              "period before (the results' 'locked')")
    print(f"ran in {elapsed:.2f} s ({duration / max(elapsed, 1e-9):.1f}x real time); wrote {args.out}")
    return 0


def _run_points(args, model, t0) -> int:
    from formats import load_tracks, save_results

    from ..pipeline.geometry import seen_markers
    from ..points import run_point_tracks

    if Path(args.input).is_dir():
        raise ValueError(f"{args.params} holds a point model, which runs on tracks files (membrane track REC first)")
    tracks = seen_markers(load_tracks(args.input), source=args.input)
    results, run = run_point_tracks(tracks, model, horizons_s=args.horizons or DEFAULT_HORIZONS_S)
    save_results(args.out, results)
    elapsed = time.perf_counter() - t0
    print(f"{args.input}: {tracks.n_frames} frames, {tracks.n_markers} markers ({len(model.measurement)} measured); "
          f"point model: {model.n_components} components, {model.n_osc} oscillators, AR({model.p}); "
          f"3-D positions written; not locked for {int((~run.locked).sum())} frames")
    print(f"ran in {elapsed:.2f} s; wrote {args.out}")
    return 0


def cmd_evaluate(args) -> int:
    check_inputs_exist(args.input, getattr(args, "truth", None), getattr(args, "params", None))

    from formats import load_results, load_tracks, load_truth, save_results
    from formats.npz import npz_kind
    from vision.recording import Recording

    from ..evaluation import evaluate, print_table, write_report
    from ..pipeline import scored_horizons_s
    from ..pipeline.geometry import seen_markers
    from ..pipeline.run import run_plan

    src = Path(args.input)
    check_output(args.report, "--report", inputs=[args.input, args.truth, args.params], folder=True)
    check_replaceable(args.report, "--report", REPORT_FILES)
    if args.point is not None and args.point < 0:
        raise ValueError(f"--point {args.point}: marker indices start at 0")
    truth = None
    tracks_pos = None
    ran = False          # the results of a run are written with the report, once it is computed
    points = point_params(args)
    given = None if args.horizons is None else tuple(args.horizons)

    def leads(t):           # the leads scored: those asked for, else one frame period and 0.05 .. 0.5 s
        return given or scored_horizons_s(float(np.median(np.diff(t))) if len(t) > 1 else 0.0)

    if points is not None:
        from ..points import run_point_tracks

        if src.is_dir() or npz_kind(src) == "results":
            raise ValueError(f"{args.params} holds a point model, which runs on tracks files")
        tracks = seen_markers(load_tracks(src), source=src)
        results, _ = run_point_tracks(tracks, points, horizons_s=leads(tracks.t))
        tracks_pos = tracks.position_mm
        ran = True
        title = f"Evaluation of the tracks {src.name} (point model)"
    elif src.is_dir():
        rec = Recording(src)
        results = run_plan(plan_for(args, rec), rec, progress=Progress("run"), horizons_s=leads(rec.t)).results
        ran = True
        truth = rec.truth
        title = f"Evaluation of {src}"
    elif npz_kind(src) == "results":
        results = load_results(src)
        title = f"Evaluation of {src.name}"
    else:  # a tracks file: run the estimator over it first, then score against the measurements
        tracks = seen_markers(load_tracks(src), source=src)
        results = run_plan(plan_for(args, tracks), tracks, horizons_s=leads(tracks.t)).results
        tracks_pos = tracks.position_mm
        ran = True
        title = f"Evaluation of the tracks {src.name}"
    if args.truth:
        truth = load_truth(args.truth, results.t.size)
    if truth is not None and not np.isfinite(truth.position_mm).any():
        raise ValueError(f"{args.truth or Path(args.input) / 'truth.npz'}: the truth has no finite position in any "
                         "frame: nothing to score against")
    ev = evaluate(results, truth, horizons=given, skip_s=args.skip, point=args.point, tracks_position_mm=tracks_pos)
    # the report's folder written whole: an interrupted or failed report leaves the old one (or none)
    with folder_written_whole(args.report, "--report", ours=REPORT_FILES) as tmp:
        if ran:
            save_results(tmp / "results.npz", results)
        write_report(results, ev, tmp, title=title)
    print_table(ev)
    print(f"wrote {Path(args.report) / 'report.md'}, {Path(args.report) / 'metrics.json'} and figures")
    return 0
