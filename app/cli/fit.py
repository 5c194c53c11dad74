"""``membrane fit``: the membrane model's likelihood fit, or the point model's."""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

from common.progress import Progress  # the commands' progress report (a tqdm bar, or a line every 10 s)

from .options import membrane_only, plan_for
from .outputs import check_inputs_exist, check_output


def cmd_fit(args) -> int:
    check_inputs_exist(args.input, getattr(args, "params", None))

    from estimator import select_measurement
    from estimator.fit.identify import fit
    from estimator.fit.orders import select_order
    from formats import load_tracks
    from vision.recording import Recording

    from ..pipeline import MarkerGeometry, marker_geometry
    from ..pipeline.geometry import seen_markers
    from ..pipeline.run import run_plan, tracks_measurement

    out = Path(args.params_out)
    check_output(out, "--params-out", inputs=[args.input, args.params])
    src = Path(args.input)
    if src.is_dir() and args.model == "points":
        raise ValueError("--model points runs on tracks files (membrane track REC first)")
    if src.is_dir():
        if args.objective == "ahead":
            raise ValueError("--objective ahead is the point model's (tracks without a rim, --model points)")
        rec = Recording(src)
        plan = plan_for(args, rec)
        model = plan.model
        print(f"{src}: tracking with the starting model (the fit uses the measured deflections)")
        run = run_plan(plan, rec, horizons_s=(), smooth=False, progress=Progress("track"))
        res = run.results
        geo = MarkerGeometry(res.frame, res.marker_xy_mm, res.measured_mm, rimless=False)
        t, meas = res.t, tuple(run.config.measurement)
    else:
        tracks = seen_markers(load_tracks(src), source=src)
        geo = marker_geometry(tracks)
        kind = args.model if args.model != "auto" else ("points" if geo.rimless else "membrane")
        if kind == "points":
            meas = select_measurement(tracks.n_markers, markers=args.measurement_markers,
                                      n_measurement=args.n_measurement, seed=args.seed)
            print(f"{src}: no membrane frame (no rim): the point model (3-D positions; --model membrane for the "
                  "membrane model)" if args.model == "auto" else f"{src}: the point model")
            return _fit_points(args, tracks, out, meas)
        if args.objective == "ahead":
            raise ValueError("--objective ahead is the point model's (tracks without a rim, --model points)")
        model = plan_for(args, tracks, geo).model
        meas = tracks_measurement(tracks, measurement_markers=args.measurement_markers,
                                  n_measurement=args.n_measurement, seed=args.seed)
        t = tracks.t
    from estimator.fit.identify import default_free

    free = args.free if args.free is not None else default_free(model, rimless=geo.rimless)
    build = lambda m: geo.config(meas, m)  # noqa: E731
    selection = None
    design = {}
    if args.select_order:
        print("comparing model orders by BIC on the training span ...")
        selection = select_order(model, build, t, geo.measured_mm, train_until=args.train_until,
                                 progress=Progress("orders"), workers=os.cpu_count() or 1)
        if selection.interrupted:               # the best so far: the best candidate fitted, no final fit
            print(f"interrupted: the best order so far {selection.chosen.changes} (of {len(selection.candidates)} "
                  "fitted), without the final fit")
            return _write_fit(args, out, src, build, geo, meas, selection.chosen.fit, selection)
        # the chosen candidate's fitted values start the final fit, which then needs only the
        # candidates' short design (8 points, one local search) instead of a search from scratch
        model = selection.chosen.fit.params
        design = {"n_design": 8, "n_local": 1}
        print(f"chosen order: {selection.chosen.changes}; its fitted values start the final fit")
    t0 = time.perf_counter()
    last = [0.0]

    def progress(n, best):
        now = time.perf_counter()
        tty = sys.stderr.isatty()
        if now - last[0] > (0.25 if tty else 10.0):      # a line every 10 s into a log, not a flood
            last[0] = now
            label = "log L" if (args.objective or "innovations") == "innovations" else "score"
            sys.stderr.write(f"{chr(13) if tty else ''}fit      {n:5d} evaluations, best {label} {best:12.2f}  "
                             f"{now - t0:6.1f} s (Ctrl-C: stop with the best so far){'' if tty else chr(10)}")
            sys.stderr.flush()

    result = fit(model, build, t, geo.measured_mm, free=free, train_until=args.train_until,
                 max_evaluations=args.max_evaluations, objective=args.objective or "innovations", progress=progress,
                 workers=os.cpu_count() or 1, **design)
    sys.stderr.write("\n")
    return _write_fit(args, out, src, build, geo, meas, result, selection)


def _write_fit(args, out, src, build, geo, meas, result, selection) -> int:
    """The parameters file of a fit (strict JSON: NaN and infinities as null) and its summary."""
    from formats import strict_json, write_text_atomic

    doc = {"input": str(src), **result.to_json(),
           "geometry": {"radius_mm": build(result.params).radius_mm, "rimless": geo.rimless,
                        "measurement_markers": list(meas)}}
    if selection is not None:
        doc["order_selection"] = selection.to_json()
    write_text_atomic(out, strict_json(doc, indent=2) + "\n")
    print(f"{'parameter':18s} {'value':>12s} {'std error':>12s}")
    for name in result.free:
        se = result.std_errors[name]
        print(f"{name:18s} {result.values[name]:12.5g} {se:12.3g}" if math.isfinite(se) else
              f"{name:18s} {result.values[name]:12.5g} {'(flat)':>12s}")
    ho = result.held_out_log_likelihood
    print(f"log-likelihood {result.log_likelihood:.2f} over {result.n_observations} measurements; AIC {result.aic:.1f}, "
          f"BIC {result.bic:.1f}" + (f"; held out {ho:.3f} per measurement" if ho is not None else ""))
    if result.marker_score is not None:
        print(f"held-out-marker log score {result.marker_score:.3f} per value (objective: {result.objective})")
    for w in result.warnings:
        print(f"warning: {w}")
    interrupted = result.interrupted or (selection is not None and selection.interrupted)
    print(f"{result.n_evaluations} likelihood evaluations in {result.seconds:.1f} s "
          f"({1e3 * result.seconds / max(result.n_evaluations, 1):.0f} ms each)"
          + ("; interrupted: the best so far" if interrupted else "") + f"; wrote {out}")
    if interrupted:                  # Ctrl-C's exit code, after the best so far is written
        print(f"membrane fit: interrupted; {out} holds the best so far", file=sys.stderr)
        return 130
    return 0


def _fit_points(args, tracks, out, meas) -> int:
    from estimator.points.fit import default_fit_horizons_s, fit_points
    from formats import strict_json, write_text_atomic

    horizons = args.fit_horizons or default_fit_horizons_s(tracks.t)
    ignored = membrane_only(args, "--free", "--M", "--N", "--n-tp", "--n-tr", "--omega-hz", "--params")
    if ignored and args.model == "points":
        raise ValueError(f"{', '.join(ignored)}: options of the membrane model; the point model chooses its orders "
                         "and frequencies from the training span (--model membrane for the membrane model)")
    if ignored:
        print(f"note: {', '.join(ignored)} are options of the membrane model and are not used by the point model, "
              "which chooses its orders and frequencies from the training span (--model membrane fits the membrane "
              "model)")
    if args.select_order:
        print("note: the point model always chooses its orders by BIC (--select-order is implied)")
    objective = "ahead" if args.objective in (None, "ahead") else args.objective
    if objective not in ("ahead", "innovations"):
        raise ValueError(f"--objective {objective}: the point model fits 'ahead' (default) or 'innovations'")
    res = fit_points(tracks.t, tracks.position_mm, meas, train_until_s=args.train_until, objective=objective,
                     fit_horizons_s=horizons, max_evaluations=min(args.max_evaluations, 150), direct=args.direct)
    doc = {"input": str(args.input), "model": "points", "objective": res.objective,
           "objective_value": res.objective_value, "report": res.report, "params": res.model.to_dict()}
    write_text_atomic(out, strict_json(doc, indent=1) + "\n")
    print(f"{res.evaluations} evaluations in {res.seconds:.1f} s; the parameters were set by the {res.objective!r} "
          f"objective; wrote {out}")
    return 0
