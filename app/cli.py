"""The ``membrane`` command.

    membrane run TRACKS.npz|REC --out results.npz [--preset paper] [model options]
    membrane simulate --preset paper --out DIR [--seconds 20] [--seed 0]
    membrane calibrate REC [--out FILE]
    membrane track REC --out tracks.npz
    membrane evaluate RESULTS.npz|REC [--truth truth.npz] --report DIR
    membrane app [REC] [--port 8080]
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from estimator import EXCITATION_SHAPES, FREQUENCY_MODES, METHODS, PAPER_N_MEASUREMENT, PRESETS
from formats.progress import Progress   # the commands' progress report (a tqdm bar, or a line every 10 s)
from .pipeline.plan import DEFAULT_HORIZONS_S, DEFAULT_SKIP_S

__all__ = ["main", "build_parser"]


def _int_list(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def _float_list(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not vals or any(not math.isfinite(v) or v < 0 for v in vals):
        raise argparse.ArgumentTypeError(f"horizons must be finite and >= 0 s, got {text!r}")
    return vals


def _number_or(word: str, what: str, positive: str | None = None):
    """An argparse type: ``word`` itself, or a number (``what`` names it in the error); with
    ``positive`` (the error's text), the number must be finite and > 0."""
    def parse(text: str):
        if text == word:
            return word
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what} or '{word}', got {text!r}") from None
        if positive is not None and not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"{positive}, got {text!r}")
        return v
    return parse


_omega_hz = _number_or("auto", "a frequency in Hz", "the frequency must be > 0 Hz")
# the gate's range is ModelParams' to check (its error names it)
_gate = _number_or("off", "a probability in [0.5, 1)")
_acquire_s = _number_or("off", "seconds", "the acquisition needs a duration > 0 s")


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a seed is a whole number >= 0, got {text!r}") from None
    if not 0 <= v < 2 ** 32:
        raise argparse.ArgumentTypeError(f"a seed must be in 0 .. 2**32 - 1, got {v}")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 1..65535, got {v}")
    return v


def _on_off(text: str) -> bool:
    if text in ("on", "off"):
        return text == "on"
    raise argparse.ArgumentTypeError(f"expected 'on' or 'off', got {text!r}")


def _add_model_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("model (defaults: the preset)")
    g.add_argument("--preset", default="default", choices=sorted(PRESETS),
                   help="the model's defaults: 'default' (M = 3, N = 2), or 'paper' (the paper's M = N = 3)")
    g.add_argument("--M", type=int, help="radial modes")
    g.add_argument("--N", type=int, help="highest angular order")
    g.add_argument("--mu", type=float, help="membrane tension (mm units, see docs)")
    g.add_argument("--d", type=float, help="damping")
    g.add_argument("--rho", type=float, help="mass density")
    g.add_argument("--params", help="model parameters from a JSON file (e.g. membrane fit --params-out); the "
                                    "options given here override it")
    g.add_argument("--omega-hz", type=_omega_hz,
                   help="the cardiac fundamental to start from, Hz (tracked from there with --frequency track); "
                        "default: found in the first --acquire-s seconds of measurements, starting from the "
                        "recording's excitation_hz hint or the preset's; 'auto': the spectral peak of a whole tracks "
                        "file")
    g.add_argument("--omega-resp-hz", type=float, help="the respiratory fundamental to start from, Hz (with --n-tr)")
    g.add_argument("--n-tr", type=int, help="harmonics of a respiratory series N_TR (default 0: one series)")
    g.add_argument("--n-sb", type=int, help="orders of respiratory sidebands of each cardiac harmonic (breathing's "
                                            "modulation of the heartbeat; default 0)")
    g.add_argument("--frequency", choices=FREQUENCY_MODES, help="fixed fundamentals, or tracked by the filter "
                                                                 "(default: track)")
    g.add_argument("--acquire-s", type=_acquire_s, help="seconds of measurements in which the fundamentals are "
                                                         "found when --omega-hz is not given (default 6; 'off')")
    g.add_argument("--rest-offsets", type=_on_off, help="a rest offset per measurement marker as a filter state "
                                                         "(default: on for tracks without a membrane frame)")
    g.add_argument("--frame-states", type=_on_off, help="a residual membrane frame (offset, two tilts) as filter "
                                                         "states (default: on when the input has a rim or frame)")
    g.add_argument("--sigma-omega", type=float, help="random walk of a tracked fundamental, rad/s per sqrt(s)")
    g.add_argument("--sigma-omega-rate", type=float, help="random walk of its rate, rad/s^2 per sqrt(s) (0: none)")
    g.add_argument("--n-tp", type=int, help="harmonics N_TP")
    g.add_argument("--n-te", type=int, help="spatial excitation functions N_TE")
    g.add_argument("--excitation", choices=EXCITATION_SHAPES, help="spatial excitation functions")
    g.add_argument("--sigma-w", type=float, help="force noise at collocation points")
    g.add_argument("--sigma-v", type=float, help="measurement noise, mm")
    g.add_argument("--sigma-theta", type=float, help="drift of the excitation coefficients")
    g.add_argument("--method", choices=METHODS, help="excitation reconstruction")
    g.add_argument("--window-s", type=float, help="setpoint fit window, s (default two periods)")
    g.add_argument("--gate", type=_gate, dest="gate_probability",
                   help="chi-square gate probability of a measurement's innovation (default 0.9999; 'off')")
    g.add_argument("--on-divergence", choices=("warn", "reset", "stop"),
                   help="when the filter diverges (innovations far beyond the model's, a runaway estimate): report it "
                        "(default), also re-initialise the filter there, or stop with an error")
    g.add_argument("--max-gap-s", type=float, help="a pause in the timestamps longer than this re-initialises the "
                                                   "filter (default 5 s; nothing is predicted across it)")
    s = p.add_argument_group("measurement points")
    s.add_argument("--n-measurement", type=int, default=None,
                   help=f"random measurement/collocation markers (default {PAPER_N_MEASUREMENT}, or all if fewer)")
    s.add_argument("--seed", type=_seed, default=0, help="seed of the random choice")
    s.add_argument("--measurement-markers", type=_int_list, help="explicit 0-based marker indices, e.g. 1,2,3")
    s.add_argument("--horizons", type=_float_list, default=None,
                   help="prediction horizons, s (default 0.05,0.1,0.2; evaluate: one frame period, 0.05 .. 0.5)")
    s.add_argument("--radius-margin", type=float, default=None,
                   help="without a membrane frame in the tracks: radius = margin x largest marker radius (1.25)")


#: ModelParams fields that the model options set (attribute of the parsed options -> field).
_MODEL_FIELDS = dict(M="M", N="N", mu="mu", d="d", rho="rho", n_tp="n_tp", n_te="n_te", excitation="excitation",
                     sigma_w="sigma_w", sigma_v="sigma_v_mm", sigma_theta="sigma_theta", method="method",
                     window_s="window_s", gate_probability="gate_probability", n_tr="n_tr", n_sb="n_sb",
                     radius_margin="radius_margin", max_gap_s="max_gap_s", on_divergence="on_divergence",
                     sigma_omega="sigma_omega", sigma_omega_rate="sigma_omega_rate")


def _options(args, **extra):
    """The model and measurement options as the plan's :class:`app.pipeline.RunOptions` (parsing only:
    :func:`app.pipeline.resolve_plan` decides everything)."""
    from .pipeline import RunOptions

    changes = {f: getattr(args, a) for a, f in _MODEL_FIELDS.items() if getattr(args, a, None) is not None}
    return RunOptions(preset=args.preset, params_path=args.params, changes=changes, frequency=args.frequency,
                      omega_hz=args.omega_hz, omega_resp_hz=args.omega_resp_hz, acquire_s=args.acquire_s,
                      rest_offsets=args.rest_offsets, frame_states=args.frame_states,
                      measurement_markers=None if args.measurement_markers is None else tuple(args.measurement_markers),
                      n_measurement=args.n_measurement, seed=args.seed,
                      horizons_s=None if getattr(args, "horizons", None) is None else tuple(args.horizons),
                      smooth=getattr(args, "smooth", True), **extra)


def _plan(args, source, **extra):
    """The run plan of the options on ``source`` (a Recording, or Tracks with their geometry)."""
    from .pipeline import InputFacts, resolve_plan

    facts = InputFacts.of_recording(source) if hasattr(source, "iter_gray") else InputFacts.of_tracks(source)
    return resolve_plan(_options(args, **extra), facts)


def check_output(path, option: str, *, inputs=(), folder: bool = False, allow=()) -> None:
    """Refuse, before any work, an output that cannot be written or would replace an input
    (the one output policy of every command): its folder must exist and be writable; a file
    output must be a regular file or not exist yet (never a directory, a device, a FIFO or a
    link to one); it must not be one of ``inputs`` (files or recording directories) nor lie
    inside an input directory, except the paths in ``allow`` (a recording's own calibration
    file, which ``calibrate`` writes); a folder output must not contain an input either."""
    import os
    import tempfile
    from pathlib import Path

    out = Path(path)
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise ValueError(f"{option} {out}: the folder {parent} does not exist")
    if not folder and out.is_dir():
        raise ValueError(f"{option} {out}: is a directory; give a file name")
    if folder and out.exists() and not out.is_dir():
        raise ValueError(f"{option} {out}: exists and is not a directory")
    if not folder and (out.exists() or out.is_symlink()) and not out.is_file():
        raise ValueError(f"{option} {out}: exists and is not a regular file (a device, a FIFO, or a link to one): "
                         "choose a file name")
    target = out.resolve()
    allowed = {Path(a).resolve() for a in allow}
    for i in inputs:
        if i is None:
            continue
        src = Path(i).resolve()
        if target == src:
            raise ValueError(f"{option} {out} would overwrite the input {i}: choose another output")
        if src.is_dir() and src in target.parents and target not in allowed:
            raise ValueError(f"{option} {out} lies inside the input {i}: choose an output outside it")
        if folder and target in src.parents:
            raise ValueError(f"{option} {out} contains the input {i}: choose another folder")
    probe_dir = target if (folder and target.is_dir()) else parent
    try:
        fd, probe = tempfile.mkstemp(dir=probe_dir, prefix=".membrane-write-check-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ValueError(f"{option} {out}: the folder {probe_dir} is not writable ({e.strerror})") from None


def _cmd_run(args) -> int:
    from pathlib import Path

    from formats import load_tracks, save_results, save_tracks
    from vision.recording import Recording

    check_output(args.out, "--out", inputs=[args.input, args.params])
    if args.tracks_out:
        check_output(args.tracks_out, "--tracks-out", inputs=[args.input, args.params])
        if Path(args.tracks_out).resolve() == Path(args.out).resolve():
            raise ValueError(f"--tracks-out and --out are the same file {args.out}")
        if not Path(args.input).is_dir():
            raise ValueError("--tracks-out is for recordings (the input is already tracks)")
    t0 = time.perf_counter()
    points = _point_params(args)
    if points is not None:
        return _run_points(args, points, t0)
    source = Recording(args.input) if Path(args.input).is_dir() else load_tracks(args.input)
    run = _plan(args, source).run(source, progress=Progress("run"))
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
    from .pipeline import run_warnings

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
    if results.locked is not None and not results.locked.all():
        un = ~results.locked
        dt = float(np.median(np.diff(results.t))) if results.t.size > 1 else 0.0
        print(f"not locked for {un.sum() * dt:.1f} s of {duration:.1f} s (last at t = {results.t[un][-1]:.2f} s): the "
              "frequencies were being found or the oscillators learnt; predictions ahead made there are the motion one "
              "period before (the results' 'locked')")
    print(f"ran in {elapsed:.2f} s ({duration / max(elapsed, 1e-9):.1f}x real time); wrote {args.out}")
    return 0


#: Options of the membrane model that the point model does not use (option, attribute).
_MEMBRANE_ONLY = dict((("--M", "M"), ("--N", "N"), ("--mu", "mu"), ("--n-tp", "n_tp"), ("--n-tr", "n_tr"),
                       ("--sigma-v", "sigma_v"), ("--sigma-theta", "sigma_theta"), ("--omega-hz", "omega_hz"),
                       ("--n-measurement", "n_measurement"), ("--free", "free"), ("--params", "params")))


def _membrane_only(args, *flags) -> list[str]:
    """Those of ``flags`` (options of :data:`_MEMBRANE_ONLY`) that were given."""
    return [f for f in flags if getattr(args, _MEMBRANE_ONLY[f], None) is not None]


def _point_params(args):
    """The point model of ``--params`` (None for a membrane model or no file); the membrane
    model's options do not apply to it and are refused beside it."""
    if not getattr(args, "params", None):
        return None
    from .points import read_point_params

    model = read_point_params(args.params)
    if model is None:
        return None
    given = _membrane_only(args, "--M", "--N", "--mu", "--n-tp", "--sigma-v", "--omega-hz", "--n-measurement",
                           "--n-tr", "--sigma-theta")
    if args.measurement_markers is not None and sorted(args.measurement_markers) != sorted(model.measurement):
        raise ValueError(f"{args.params} holds a point model fitted with measurement markers "
                         f"{list(model.measurement)}; --measurement-markers {','.join(map(str, args.measurement_markers))} cannot change them "
                         "(fit again)")
    if given:
        print(f"note: {', '.join(given)}: options of the membrane model, not used by the point model in {args.params} "
              "(it has its own orders, noise and measurement markers; fit again to change them)", file=sys.stderr)
    return model


def _run_points(args, model, t0) -> int:
    from pathlib import Path

    from formats import load_tracks, save_results

    from .points import run_point_tracks

    if Path(args.input).is_dir():
        raise ValueError(f"{args.params} holds a point model, which runs on tracks files (membrane track REC first)")
    tracks = load_tracks(args.input)
    results, run = run_point_tracks(tracks, model, horizons_s=args.horizons or DEFAULT_HORIZONS_S)
    save_results(args.out, results)
    elapsed = time.perf_counter() - t0
    print(f"{args.input}: {tracks.n_frames} frames, {tracks.n_markers} markers ({len(model.measurement)} measured); "
          f"point model: {model.n_components} components, {model.n_osc} oscillators, AR({model.p}); "
          f"3-D positions written; not locked for {int((~run.locked).sum())} frames")
    print(f"ran in {elapsed:.2f} s; wrote {args.out}")
    return 0


def _fit_points(args, tracks, out, meas) -> int:
    import json

    from estimator.points_fit import fit_points
    from formats import write_text_atomic

    horizons = args.fit_horizons or (round(float(np.median(np.diff(tracks.t))), 9), 0.4)
    ignored = _membrane_only(args, "--free", "--M", "--N", "--n-tp", "--n-tr", "--omega-hz", "--params")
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
                     fit_horizons_s=horizons, max_evaluations=min(args.max_evaluations, 150))
    doc = {"input": str(args.input), "model": "points", "objective": res.objective,
           "objective_value": res.objective_value, "report": res.report, "params": res.model.to_dict()}
    write_text_atomic(out, json.dumps(doc, indent=1) + "\n")
    print(f"{res.evaluations} evaluations in {res.seconds:.1f} s; the parameters were set by the {res.objective!r} "
          f"objective; wrote {out}")
    return 0


def _cmd_calibrate(args) -> int:
    from pathlib import Path

    from vision.calibrate import calibrate_stereo
    from vision.calibration import save_calibration
    from vision.recording import Recording

    # the recording's own calibration file is not read: calibrate replaces it (even a broken one, with --force)
    rec = Recording(args.recording, read_calibration=False)
    out = Path(args.out) if args.out else rec.path / rec.meta.calibration
    check_output(out, "--out", inputs=[rec.path], allow=[rec.path / rec.meta.calibration])
    if out.exists() and not args.force:                    # refused before calibrating, not after
        raise ValueError(f"{out} exists; use --out FILE or --force to replace it")
    if rec.board is None:
        raise ValueError(f"{rec.path / 'recording.json'}: no 'board' (cols, rows, square_mm) to calibrate with")
    pairs = rec.calibration_pairs()
    if not pairs:
        raise ValueError(f"{rec.path}: no chessboard pairs in calibration/")
    b = rec.board
    cal, rep = calibrate_stereo(pairs, b["cols"], b["rows"], b["square_mm"], rec.image_size)
    print(f"{len(rep.pairs_used)} of {len(pairs)} pairs used" + (f" (board not found in {', '.join(rep.pairs_rejected)})"
                                                              if rep.pairs_rejected else ""))
    print(f"RMS reprojection error: left {rep.rms_left:.4f} px, right {rep.rms_right:.4f} px, "
          f"stereo {rep.rms_stereo:.4f} px")
    print(f"focal lengths: left {cal.K1[0, 0]:.2f} / {cal.K1[1, 1]:.2f} px, right {cal.K2[0, 0]:.2f} / "
          f"{cal.K2[1, 1]:.2f} px; baseline {cal.baseline_mm:.3f} mm")
    ref = None
    if (rec.path / rec.meta.calibration).is_file():
        try:
            from vision.calibration import load_calibration

            ref = load_calibration(rec.path / rec.meta.calibration)
        except ValueError as e:
            print(f"the recording's {rec.meta.calibration} is not readable ({e}); not compared")
    if ref is not None:
        rel = lambda a, b: 100 * (a / b - 1)  # noqa: E731
        print(f"against the recording's {rec.meta.calibration}: focal "
              f"{rel(cal.K1[0, 0], ref.K1[0, 0]):+.3f}% / {rel(cal.K1[1, 1], ref.K1[1, 1]):+.3f}% (left), "
              f"{rel(cal.K2[0, 0], ref.K2[0, 0]):+.3f}% / {rel(cal.K2[1, 1], ref.K2[1, 1]):+.3f}% (right), "
              f"baseline {rel(cal.baseline_mm, ref.baseline_mm):+.3f}%")
    save_calibration(out, cal, rms_px=rep.rms_stereo)
    print(f"wrote {out}")
    return 0


def _cmd_track(args) -> int:
    from formats import save_tracks
    from vision.recording import Recording

    from .pipeline import track_only

    check_output(args.out, "--out", inputs=[args.recording])
    rec = Recording(args.recording)
    tracks = track_only(rec, progress=Progress("track"))
    save_tracks(args.out, tracks)
    seen = tracks.available()
    print(f"{rec.n_frames} frames, {tracks.n_markers} markers, {seen.sum(axis=1).mean():.1f} measured per frame; "
          f"wrote {args.out}")
    return 0


def _cmd_simulate(args) -> int:
    from simulator import simulate_recording

    if not (math.isfinite(args.seconds) and 0 < args.seconds <= MAX_SIMULATE_S):
        raise ValueError(f"--seconds {args.seconds:g}: a simulated recording lasts more than 0 and at most "
                         f"{MAX_SIMULATE_S:g} s (an hour of 72 fps stereo PNGs is about 13 GB and hours of rendering)")
    check_output(args.out, "--out", folder=True)

    simulate_recording(args.out, preset_name=args.preset, seconds=args.seconds, seed=args.seed, workers=args.workers)
    return 0


#: The longest recording ``membrane simulate`` makes, s.
MAX_SIMULATE_S = 3600.0


def _cmd_evaluate(args) -> int:
    from pathlib import Path

    from formats import load_results, load_tracks, load_truth, read_npz, save_results
    from vision.recording import Recording

    from .evaluation import evaluate, print_table, write_report
    from .pipeline import scored_horizons_s

    src = Path(args.input)
    check_output(args.report, "--report", inputs=[args.input, args.truth, args.params], folder=True)
    if args.point is not None and args.point < 0:
        raise ValueError(f"--point {args.point}: marker indices start at 0")
    truth = None
    tracks_pos = None
    ran = False          # the results of a run are written with the report, once it is computed
    points = _point_params(args)
    given = None if args.horizons is None else tuple(args.horizons)

    def leads(t):           # the leads scored: those asked for, else one frame period and 0.05 .. 0.5 s
        return given or scored_horizons_s(float(np.median(np.diff(t))) if len(t) > 1 else 0.0)

    if points is not None:
        from .points import run_point_tracks

        if src.is_dir() or "prior_mm" in read_npz(src):
            raise ValueError(f"{args.params} holds a point model, which runs on tracks files")
        tracks = load_tracks(src)
        results, _ = run_point_tracks(tracks, points, horizons_s=leads(tracks.t))
        tracks_pos = tracks.position_mm
        ran = True
        title = f"Evaluation of the tracks {src.name} (point model)"
    elif src.is_dir():
        rec = Recording(src)
        results = _plan(args, rec).run(rec, progress=Progress("run"), horizons_s=leads(rec.t)).results
        ran = True
        truth = rec.truth
        title = f"Evaluation of {src}"
    elif "prior_mm" in read_npz(src):
        results = load_results(src)
        title = f"Evaluation of {src.name}"
    else:  # a tracks file: run the estimator over it first, then score against the measurements
        tracks = load_tracks(src)
        results = _plan(args, tracks).run(tracks, horizons_s=leads(tracks.t)).results
        tracks_pos = tracks.position_mm
        ran = True
        title = f"Evaluation of the tracks {src.name}"
    if args.truth:
        truth = load_truth(args.truth, results.t.size)
    ev = evaluate(results, truth, horizons=given, skip_s=args.skip, point=args.point, tracks_position_mm=tracks_pos)
    Path(args.report).mkdir(parents=True, exist_ok=True)
    if ran:
        save_results(Path(args.report) / "results.npz", results)
    path = write_report(results, ev, args.report, title=title)
    print_table(ev)
    print(f"wrote {path}, {Path(args.report) / 'metrics.json'} and figures")
    return 0


def _free_list(text: str) -> list[str]:
    names = [v.strip() for v in text.split(",") if v.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected comma-separated parameter names")
    return names


def _cmd_fit(args) -> int:
    import json
    from pathlib import Path

    from estimator import select_measurement
    from estimator.identify import fit, select_order
    from formats import load_tracks, write_text_atomic
    from vision.recording import Recording

    from .pipeline import MarkerGeometry, marker_geometry

    out = Path(args.params_out)
    check_output(out, "--params-out", inputs=[args.input, args.params])
    src = Path(args.input)
    if src.is_dir() and args.model == "points":
        raise ValueError("--model points runs on tracks files (membrane track REC first)")
    if src.is_dir():
        if args.objective == "ahead":
            raise ValueError("--objective ahead is the point model's (tracks without a rim, --model points)")
        rec = Recording(src)
        plan = _plan(args, rec)
        model = plan.model
        print(f"{src}: tracking with the starting model (the fit uses the measured deflections)")
        run = plan.run(rec, horizons_s=(), smooth=False, progress=Progress("track"))
        res = run.results
        geo = MarkerGeometry(res.frame, res.marker_xy_mm, res.measured_mm, rimless=False)
        t, meas = res.t, tuple(run.config.measurement)
    else:
        tracks = load_tracks(src)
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
        model = _plan(args, tracks).model
        meas = select_measurement(tracks.n_markers, markers=args.measurement_markers, n_measurement=args.n_measurement,
                                  seed=args.seed)
        t = tracks.t
    from estimator.identify import default_free

    free = args.free if args.free is not None else default_free(model, rimless=geo.rimless)
    build = lambda m: geo.config(meas, m)  # noqa: E731
    selection = None
    if args.select_order:
        print("comparing model orders by BIC on the training span ...")
        selection = select_order(model, build, t, geo.measured_mm, train_until=args.train_until,
                                 progress=Progress("orders"))
        model = model.replace(**selection.chosen.changes)
        print(f"chosen order: {selection.chosen.changes}")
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
                 max_evaluations=args.max_evaluations, objective=args.objective or "innovations", progress=progress)
    sys.stderr.write("\n")
    doc = {"input": str(src), **result.to_json(),
           "geometry": {"radius_mm": build(result.params).radius_mm, "rimless": geo.rimless,
                        "measurement_markers": list(meas)}}
    if selection is not None:
        doc["order_selection"] = selection.to_json()
    write_text_atomic(out, json.dumps(doc, indent=2) + "\n")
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
    print(f"{result.n_evaluations} likelihood evaluations in {result.seconds:.1f} s "
          f"({1e3 * result.seconds / max(result.n_evaluations, 1):.0f} ms each)"
          + ("; interrupted: the best so far" if result.interrupted else "") + f"; wrote {out}")
    return 0


def _cmd_sweep(args) -> int:
    from pathlib import Path

    from .sweep import read_spec, run_sweep, write_sweep_report, write_tables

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


def _cmd_export(args) -> int:
    from .export import export_playback
    from .session import Session

    from pathlib import Path

    check_output(args.out, "--out", inputs=[args.recording], folder=True)
    if Path(args.recording).resolve() in Path(args.out).resolve().parents:
        raise ValueError(f"--out {args.out} lies inside the recording {args.recording}: choose a folder outside it "
                         "(a recording is other people's data; nothing is written into it)")
    if args.every < 1:
        raise ValueError(f"--every must be >= 1, got {args.every}")
    if not (math.isfinite(args.exaggerate) and 1.0 <= args.exaggerate <= 50.0):
        raise ValueError(f"--exaggerate must be in [1, 50], got {args.exaggerate}")
    if args.seconds is not None and not (math.isfinite(args.seconds) and args.seconds > 0):
        raise ValueError(f"--seconds must be > 0, got {args.seconds}")
    from .session import COLOR_BY

    if args.color_by not in COLOR_BY:
        raise ValueError(f"--color-by must be one of {', '.join(COLOR_BY)}, got {args.color_by!r}")
    session = Session(args.recording, log=print)
    out = export_playback(session, args.out, every=args.every, seconds=args.seconds, images=args.images,
                          color_by=args.color_by, exaggerate=args.exaggerate, progress=Progress("export"))
    p = out["paths"]
    print(f"{out['frames']} frames ({out['bytes'] / 1e6:.1f} MB): wrote {p['viser']}, {p['html']} (opens offline) "
          f"and {p['viewer']} (viewer.html?playbackPath=membrane.viser over HTTP)")
    return 0


def _cmd_app(args) -> int:
    import socket
    from pathlib import Path

    from .viewer import serve

    try:
        infos = socket.getaddrinfo(args.host, args.port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as e:
        raise ValueError(f"--host {args.host!r}: not an address of this machine ({e})") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as probe:   # refused now, not after the tracking
        try:
            probe.bind(addr)
        except OSError as e:
            import errno

            why = ("another program serves on that port? choose --port" if e.errno == errno.EADDRINUSE else
                   "not an address of this machine" if e.errno == errno.EADDRNOTAVAIL else "")
            raise ValueError(f"cannot serve at {args.host}:{args.port}: {e.strerror or e}" + (f" ({why})" if why else
                                                                                                 "")) from None
    import ipaddress

    try:
        loopback = ipaddress.ip_address(addr[0]).is_loopback
    except ValueError:
        loopback = False
    if not loopback:
        print(f"warning: --host {args.host} listens on {addr[0]}, not only this machine: anyone who can reach "
              "it on the network can open the app, change the shared model and write exports on this server. Use the default "
              "127.0.0.1 (and an SSH tunnel) unless that is what you want.", file=sys.stderr)
    path, model, n_meas = _app_model(args)
    save_dir = None
    if args.save_dir:
        check_output(Path(args.save_dir) / "fitted.json", "--save-dir", inputs=[path, args.params])
        save_dir = Path(args.save_dir)
    from .session import Selection

    serve(path, host=args.host, port=args.port, model=model, save_dir=save_dir,
          selection=Selection(n_measurement=n_meas, seed=args.seed))
    return 0


def _app_model(args):
    """The app's input and model: the same model options, ``--params`` and policies as ``membrane run``."""
    from pathlib import Path

    from formats import load_tracks
    from vision.recording import Recording

    from .sample import ensure_sample_recording

    if args.measurement_markers:
        raise ValueError("--measurement-markers: the app chooses measurement markers at random (--n-measurement, "
                         "--seed; the panel changes them)")
    if _point_params(args) is not None:
        raise ValueError(f"--params {args.params} is a point model (membrane fit --model points): the app runs the "
                         "membrane model; open the point model's results with membrane run / evaluate")
    path = Path(args.recording) if args.recording is not None else ensure_sample_recording()
    if not path.exists():
        raise ValueError(f"{path}: no such recording directory or tracks file")
    source = Recording(path) if path.is_dir() else load_tracks(path)
    plan = _plan(args, source, few_markers=True)
    return path, plan.model, plan.n_measurement


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="membrane", description="Model-based motion estimation of elastic surfaces")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the estimator over a tracks file or a recording and write results")
    run.add_argument("input", help="tracks .npz or recording directory (spec: shared/spec/recording-format.md)")
    run.add_argument("--out", required=True, help="results .npz to write")
    run.add_argument("--tracks-out", help="with a recording: also write the measured tracks here")
    run.add_argument("--smooth", type=_on_off, default=True, help="also the RTS-smoothed deflection from all frames "
                                                                  "(smoothed_mm; on|off, default on)")
    _add_model_options(run)
    run.set_defaults(func=_cmd_run)

    from simulator import SIM_PRESETS

    sim = sub.add_parser("simulate", help="generate a synthetic stereo recording with ground truth")
    sim.add_argument("--preset", default="paper", choices=sorted(SIM_PRESETS))
    sim.add_argument("--out", required=True, help="recording directory to create")
    sim.add_argument("--seconds", type=float, default=20.0)
    sim.add_argument("--seed", type=_seed, default=0)
    sim.add_argument("--workers", type=int, default=2, help="render processes")
    sim.set_defaults(func=_cmd_simulate)

    cal = sub.add_parser("calibrate", help="stereo calibration from the recording's chessboard pairs")
    cal.add_argument("recording")
    cal.add_argument("--out", help="calibration file to write (default: the recording's calibration.yaml)")
    cal.add_argument("--force", action="store_true", help="replace an existing file")
    cal.set_defaults(func=_cmd_calibrate)

    trk = sub.add_parser("track", help="vision only: 3-D marker tracks of a recording")
    trk.add_argument("recording")
    trk.add_argument("--out", required=True, help="tracks .npz to write")
    trk.set_defaults(func=_cmd_track)

    ev = sub.add_parser("evaluate", help="the paper's table and figures, against baselines")
    ev.add_argument("input", help="results .npz, or tracks .npz or a recording directory (run, then evaluate)")
    ev.add_argument("--truth", help="truth.npz of the recording the results come from")
    ev.add_argument("--report", required=True, help="directory for report.md, metrics.json and figures")
    ev.add_argument("--skip", type=float, default=DEFAULT_SKIP_S, help="start-up not scored, s")
    ev.add_argument("--point", type=int, help="marker shown in the deflection figure (default: a held-out one)")
    ev.add_argument("--smooth", type=_on_off, default=True, help="smooth the run too (the 'smoothed' row; on|off)")
    _add_model_options(ev)
    ev.set_defaults(func=_cmd_evaluate)

    ft = sub.add_parser("fit", help="fit the model to tracks or a recording by maximum likelihood")
    ft.add_argument("input", help="tracks .npz or recording directory")
    ft.add_argument("--params-out", required=True, help="JSON file of the fitted parameters (what --params reads)")
    ft.add_argument("--free", type=_free_list, help="parameters to fit, e.g. mu,d,sigma_w,sigma_v_mm,sigma_theta,omega "
                                                    "(default those, radius_margin without a rim)")
    ft.add_argument("--train-until", type=float, help="fit on the frames before this time, s (the rest: held out)")
    ft.add_argument("--select-order", action="store_true", help="first choose M, N, N_TP, N_TR, N_TE and the "
                                                                "excitation shapes by BIC")
    ft.add_argument("--max-evaluations", type=_positive_int, default=400,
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
    ft.add_argument("--fit-horizons", type=_float_list, help="horizons of the 'ahead' objective, s (default: one "
                                                             "frame and 0.4 s)")
    _add_model_options(ft)
    ft.set_defaults(func=_cmd_fit)

    sw = sub.add_parser("sweep", help="many inputs x many model settings on Dask: one table, a report")
    sw.add_argument("spec", help="the sweep's TOML spec (inputs, [grid], [random], horizons_s, [fit]; see app/sweep.py)")
    sw.add_argument("--out", required=True, help="folder for results.parquet, results.csv, report.md and the cache")
    sw.add_argument("--scheduler", help="address of an existing Dask scheduler (default: a LocalCluster)")
    sw.add_argument("--workers", type=_positive_int, help="LocalCluster worker processes (default: one per core)")
    sw.add_argument("--max-tasks", type=_positive_int, default=10_000,
                    help="refuse a sweep of more tasks than this before any work (default 10,000)")
    sw.set_defaults(func=_cmd_sweep)

    ex = sub.add_parser("export", help="the playback of a recording as a viser scene file and a static HTML viewer")
    ex.add_argument("recording", help="recording directory")
    ex.add_argument("--out", required=True, help="folder for membrane.viser, index.html and viewer.html")
    ex.add_argument("--every", type=int, default=1, help="record every N-th frame (default 1)")
    ex.add_argument("--seconds", type=float, help="only the first S seconds")
    ex.add_argument("--images", type=_on_off, default=False, help="the cameras' images on their frusta (default off)")
    ex.add_argument("--color-by", default="deflection", help="deflection or std (default deflection)")
    ex.add_argument("--exaggerate", type=float, default=1.0, help="deflection exaggeration, 1..50 (default 1)")
    ex.set_defaults(func=_cmd_export)

    ap = sub.add_parser("app", help="the web app: play back a recording or tracks, inspect tracking, tune the model")
    ap.add_argument("recording", nargs="?", help="recording directory or tracks .npz (default: the sample recording)")
    ap.add_argument("--port", type=_port, default=8080, help="TCP port, 1..65535 (default 8080)")
    ap.add_argument("--host", default="127.0.0.1", help="address to listen on (default: this machine only)")
    ap.add_argument("--save-dir", help="folder where the panel's 'Save model' writes fitted.json (the parameters "
                                       "file that run --params reads); default: no saving")
    _add_model_options(ap)
    ap.set_defaults(func=_cmd_app)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C: every atomic write under way removes its
    partial file (the previous file stays), and the command ends with 143."""


def _on_sigterm(signum, frame):
    raise Terminated()


def main(argv=None) -> int:
    import signal
    import threading

    parser = build_parser()
    args = parser.parse_args(argv)
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return args.func(args)
    except (ValueError, OSError) as e:
        print(f"membrane {args.command}: error: {e}", file=sys.stderr)
        return 2
    except Terminated:
        print(f"membrane {args.command}: terminated (SIGTERM); partial files removed", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"membrane {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
