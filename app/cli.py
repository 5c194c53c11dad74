"""The ``membrane`` command.

    membrane run TRACKS.npz --out results.npz [--preset paper] [model options]
    membrane simulate --preset paper --out DIR [--seconds 20] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from estimator import METHODS, PAPER_N_MEASUREMENT, PRESETS
from estimator.model import EXCITATION_SHAPES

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


def _add_model_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("model (defaults: the preset)")
    g.add_argument("--preset", default="paper", choices=sorted(PRESETS))
    g.add_argument("--M", type=int, help="radial modes")
    g.add_argument("--N", type=int, help="highest angular order")
    g.add_argument("--mu", type=float, help="membrane tension (mm units, see docs)")
    g.add_argument("--d", type=float, help="damping")
    g.add_argument("--rho", type=float, help="mass density")
    g.add_argument("--omega-hz", type=float, help="excitation fundamental, Hz")
    g.add_argument("--n-tp", type=int, help="harmonics N_TP")
    g.add_argument("--n-te", type=int, help="spatial excitation functions N_TE")
    g.add_argument("--excitation", choices=EXCITATION_SHAPES, help="spatial excitation functions")
    g.add_argument("--sigma-w", type=float, help="force noise at collocation points")
    g.add_argument("--sigma-v", type=float, help="measurement noise, mm")
    g.add_argument("--sigma-theta", type=float, help="drift of the excitation coefficients")
    g.add_argument("--method", choices=METHODS, help="excitation reconstruction")
    g.add_argument("--window-s", type=float, help="setpoint fit window, s (default two periods)")
    g.add_argument("--gate", type=float, dest="gate_probability", help="chi-square gate probability, e.g. 0.999")
    s = p.add_argument_group("measurement points")
    s.add_argument("--n-measurement", type=int, default=None,
                   help=f"random measurement/collocation markers (default {PAPER_N_MEASUREMENT}, or all if fewer)")
    s.add_argument("--seed", type=int, default=0, help="seed of the random choice")
    s.add_argument("--measurement-markers", type=_int_list, help="explicit 0-based marker indices, e.g. 1,2,3")
    s.add_argument("--horizons", type=_float_list, default=[0.05, 0.1, 0.2], help="prediction horizons, s")
    s.add_argument("--radius-margin", type=float, default=None,
                   help="without a membrane frame in the tracks: radius = margin x largest marker radius (1.25)")


def _model_params(args) -> dict:
    params = dict(M=args.M, N=args.N, mu=args.mu, d=args.d, rho=args.rho, n_tp=args.n_tp, n_te=args.n_te,
                  excitation=args.excitation, sigma_w=args.sigma_w, sigma_v_mm=args.sigma_v,
                  sigma_theta=args.sigma_theta, method=args.method, window_s=args.window_s,
                  gate_probability=args.gate_probability)
    if args.omega_hz is not None:
        params["omega"] = 2 * math.pi * args.omega_hz
    return params


def _cmd_run(args) -> int:
    from vision.formats import load_tracks, save_results

    from .pipeline import run_tracks

    tracks = load_tracks(args.input)
    n_meas = args.n_measurement
    if args.measurement_markers is None and n_meas is None:
        n_meas = min(PAPER_N_MEASUREMENT, tracks.n_markers)
    extra = {} if args.radius_margin is None else {"radius_margin": args.radius_margin}
    t0 = time.perf_counter()
    results = run_tracks(tracks, measurement_markers=args.measurement_markers, n_measurement=n_meas, seed=args.seed,
                         horizons_s=args.horizons, preset_name=args.preset, **extra, **_model_params(args))
    elapsed = time.perf_counter() - t0
    save_results(args.out, results)
    n_used = results.extra["used"].sum(axis=1)
    duration = tracks.t[-1] - tracks.t[0]
    print(f"{args.input}: {tracks.n_frames} frames, {tracks.n_markers} markers "
          f"({int(results.is_measurement.sum())} measurement, {int((~results.is_measurement).sum())} held out), "
          f"{n_used.mean():.1f} measurements used per frame on average")
    print(f"ran in {elapsed:.2f} s ({duration / max(elapsed, 1e-9):.0f}x real time); wrote {args.out}")
    return 0


def _cmd_simulate(args) -> int:
    from vision.simulator import simulate_recording

    simulate_recording(args.out, preset_name=args.preset, seconds=args.seconds, seed=args.seed, workers=args.workers)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="membrane", description="Model-based motion estimation of elastic surfaces")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the estimator over a tracks file and write results")
    run.add_argument("input", help="tracks .npz (spec: shared/spec/recording-format.md)")
    run.add_argument("--out", required=True, help="results .npz to write")
    _add_model_options(run)
    run.set_defaults(func=_cmd_run)

    from vision.simulator.scene import PRESETS as SIM_PRESETS

    sim = sub.add_parser("simulate", help="generate a synthetic stereo recording with ground truth")
    sim.add_argument("--preset", default="paper", choices=sorted(SIM_PRESETS))
    sim.add_argument("--out", required=True, help="recording directory to create")
    sim.add_argument("--seconds", type=float, default=20.0)
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--workers", type=int, default=2, help="render processes")
    sim.set_defaults(func=_cmd_simulate)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError) as e:
        print(f"membrane {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
