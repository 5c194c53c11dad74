"""The options every command shares: value parsers, the model and measurement options, and
their translation into the run plan's :class:`app.pipeline.RunOptions` (parsing only)."""

from __future__ import annotations

import argparse
import json
import math
import sys

from estimator import EXCITATION_SHAPES, FREQUENCY_MODES, METHODS, PAPER_N_MEASUREMENT, PRESETS


def int_list(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def points_xy_value(text: str) -> list[list[float]]:
    """``--points-xy``: points of interest ``x,y;x,y;...`` (mm, membrane coordinates), or a JSON file
    holding a list of ``[x, y]`` (``recording.json``'s ``points_xy_mm`` form)."""
    from formats.recording import RecordingError, check_points_xy

    if text.strip().endswith(".json"):
        try:
            value = json.loads(open(text).read())
        except OSError as e:
            raise argparse.ArgumentTypeError(f"--points-xy: cannot read {text}: {e.strerror}") from None
        except (ValueError, RecursionError) as e:
            raise argparse.ArgumentTypeError(f"--points-xy: {text} is not valid JSON ({e})") from None
        where = f"--points-xy {text}"
    else:
        try:
            value = [[float(v) for v in pair.split(",")] for pair in text.split(";") if pair.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"--points-xy: expected x,y;x,y;... in mm (or a .json file), got "
                                             f"{text!r}") from None
        where = "--points-xy"
    try:
        return check_points_xy(value, where).tolist()
    except RecordingError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def float_list(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not vals or any(not math.isfinite(v) or v < 0 for v in vals):
        raise argparse.ArgumentTypeError(f"horizons must be finite and >= 0 s, got {text!r}")
    return vals


def number_or(word: str, what: str, positive: str | None = None):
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


def seed_value(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a seed is a whole number >= 0, got {text!r}") from None
    if not 0 <= v < 2 ** 32:
        raise argparse.ArgumentTypeError(f"a seed must be in 0 .. 2**32 - 1, got {v}")
    return v


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def port_number(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 1..65535, got {v}")
    return v


def on_off(text: str) -> bool:
    if text in ("on", "off"):
        return text == "on"
    raise argparse.ArgumentTypeError(f"expected 'on' or 'off', got {text!r}")


def free_list(text: str) -> list[str]:
    names = [v.strip() for v in text.split(",") if v.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected comma-separated parameter names")
    return names


acquire_s_value = number_or("off", "seconds", "the acquisition needs a duration > 0 s")


gate_value = number_or("off", "a probability in [0.5, 1)")


omega_hz_value = number_or("auto", "a frequency in Hz", "the frequency must be > 0 Hz")


def add_model_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("model (defaults: the preset)")
    g.add_argument("--preset", default="default", choices=sorted(PRESETS),
                   help="the model's defaults: 'default' (M = 3, N = 1), or 'paper' (the paper's M = N = 3)")
    g.add_argument("--M", type=int, help="radial modes")
    g.add_argument("--N", type=int, help="highest angular order")
    g.add_argument("--mu", type=float, help="membrane tension (mm units, see docs)")
    g.add_argument("--d", type=float, help="damping")
    g.add_argument("--rho", type=float, help="mass density")
    g.add_argument("--params", help="model parameters from a JSON file (e.g. membrane fit --params-out); the "
                                    "options given here override it")
    g.add_argument("--omega-hz", type=omega_hz_value,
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
    g.add_argument("--acquire-s", type=acquire_s_value, help="seconds of measurements in which the fundamentals are "
                                                         "found when --omega-hz is not given (default 6; 'off')")
    g.add_argument("--rest-offsets", type=on_off, help="a rest offset per measurement marker as a filter state "
                                                         "(default: on for tracks without a membrane frame)")
    g.add_argument("--frame-states", type=on_off, help="a residual membrane frame (offset, two tilts) as filter "
                                                         "states (default: on when the input has a rim or frame)")
    g.add_argument("--identify-mu", type=on_off, help="identify mu from the acquisition spans (3 and 6 s) and switch to "
                                                        "it where it differs by more than 10 %% (default on; off: --mu as "
                                                        "given)")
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
    g.add_argument("--gate", type=gate_value, dest="gate_probability",
                   help="chi-square gate probability of a measurement's innovation (default 0.9999; 'off')")
    g.add_argument("--on-divergence", choices=("warn", "reset", "stop"),
                   help="when the filter diverges (innovations far beyond the model's, a runaway estimate): report it "
                        "(default), also re-initialise the filter there, or stop with an error")
    g.add_argument("--max-gap-s", type=float, help="a pause in the timestamps longer than this re-initialises the "
                                                   "filter (default 5 s; nothing is predicted across it)")
    s = p.add_argument_group("measurement points")
    s.add_argument("--n-measurement", type=int, default=None,
                   help=f"random measurement/collocation markers (default {PAPER_N_MEASUREMENT}, or all if fewer)")
    s.add_argument("--seed", type=seed_value, default=0, help="seed of the random choice")
    s.add_argument("--measurement-markers", type=int_list, help="explicit 0-based marker indices, e.g. 1,2,3")
    s.add_argument("--horizons", type=float_list, default=None,
                   help="prediction horizons, s (default 0.05,0.1,0.2; evaluate: one frame period, 0.05 .. 0.5)")
    s.add_argument("--radius-margin", type=float, default=None,
                   help="without a membrane frame in the tracks: radius = margin x largest marker radius (1.25)")
    add_vision_options(p)


def add_vision_options(p) -> None:
    """What a recording's tracker follows: ``--surface`` and ``--points-xy``."""
    v = p.add_argument_group("surface and points of interest (recordings)")
    v.add_argument("--surface", choices=("auto", "markers", "texture"), default="auto",
                   help="follow glued markers or the surface's own texture; auto (default): recording.json's "
                        "membrane.surface, else markers, else the texture where no marker is found")
    v.add_argument("--points-xy", type=points_xy_value, default=None,
                   help="points of interest x,y;x,y;... in mm, membrane coordinates (or a .json file of [x, y] "
                        "pairs): predicted, scored, never measurements; replace recording.json's points_xy_mm")


#: ModelParams fields that the model options set (attribute of the parsed options -> field).
MODEL_FIELDS = dict(M="M", N="N", mu="mu", d="d", rho="rho", n_tp="n_tp", n_te="n_te", excitation="excitation",
                     sigma_w="sigma_w", sigma_v="sigma_v_mm", sigma_theta="sigma_theta", method="method",
                     window_s="window_s", gate_probability="gate_probability", n_tr="n_tr", n_sb="n_sb",
                     radius_margin="radius_margin", max_gap_s="max_gap_s", on_divergence="on_divergence",
                     sigma_omega="sigma_omega", sigma_omega_rate="sigma_omega_rate", identify_mu="identify_mu")


def run_options(args, **extra):
    """The model and measurement options as the plan's :class:`app.pipeline.RunOptions` (parsing only:
    :func:`app.pipeline.resolve_plan` decides everything)."""
    from ..pipeline import RunOptions

    changes = {f: getattr(args, a) for a, f in MODEL_FIELDS.items() if getattr(args, a, None) is not None}
    return RunOptions(preset=args.preset, params_path=args.params, changes=changes, frequency=args.frequency,
                      omega_hz=args.omega_hz, omega_resp_hz=args.omega_resp_hz, acquire_s=args.acquire_s,
                      rest_offsets=args.rest_offsets, frame_states=args.frame_states,
                      measurement_markers=None if args.measurement_markers is None else tuple(args.measurement_markers),
                      n_measurement=args.n_measurement, seed=args.seed,
                      horizons_s=None if getattr(args, "horizons", None) is None else tuple(args.horizons),
                      smooth=getattr(args, "smooth", True), surface=getattr(args, "surface", "auto"),
                      points_xy=getattr(args, "points_xy", None), **extra)


def plan_for(args, source, geometry=None, **extra):
    """The run plan of the options on ``source`` (a Recording, or Tracks with their ``geometry``
    when it is known already)."""
    from ..pipeline import InputFacts, resolve_plan

    return resolve_plan(run_options(args, **extra), InputFacts.of(source, geometry))


#: Options of the membrane model that the point model does not use (option, attribute).
MEMBRANE_ONLY = dict((("--M", "M"), ("--N", "N"), ("--mu", "mu"), ("--n-tp", "n_tp"), ("--n-tr", "n_tr"),
                       ("--sigma-v", "sigma_v"), ("--sigma-theta", "sigma_theta"), ("--omega-hz", "omega_hz"),
                       ("--n-measurement", "n_measurement"), ("--free", "free"), ("--params", "params"),
                       ("--identify-mu", "identify_mu")))


def membrane_only(args, *flags) -> list[str]:
    """Those of ``flags`` (options of :data:`MEMBRANE_ONLY`) that were given."""
    return [f for f in flags if getattr(args, MEMBRANE_ONLY[f], None) is not None]


def point_params(args):
    """The point model of ``--params`` (None for a membrane model or no file); the membrane
    model's options do not apply to it and are refused beside it."""
    if not getattr(args, "params", None):
        return None
    from ..pipeline.plan import read_point_params

    model = read_point_params(args.params)
    if model is None:
        return None
    given = membrane_only(args, "--M", "--N", "--mu", "--n-tp", "--sigma-v", "--omega-hz", "--n-measurement",
                           "--n-tr", "--sigma-theta")
    if args.measurement_markers is not None and sorted(args.measurement_markers) != sorted(model.measurement):
        raise ValueError(f"{args.params} holds a point model fitted with measurement markers "
                         f"{list(model.measurement)}; --measurement-markers {','.join(map(str, args.measurement_markers))} cannot change them "
                         "(fit again)")
    if given:
        print(f"note: {', '.join(given)}: options of the membrane model, not used by the point model in {args.params} "
              "(it has its own orders, noise and measurement markers; fit again to change them)", file=sys.stderr)
    return model
