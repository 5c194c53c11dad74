"""The run plan: what a run is, decided once from the user's options, a parameters file and the data.

Every command, the app's session, sweeps and the benchmarks describe what the user said as
:class:`RunOptions` (None: not said), describe the input as :class:`InputFacts`, and call
:func:`resolve_plan`. The policies live here and nowhere else:

- the defaults of a run: :data:`DEFAULT_FREQUENCY` (fundamentals tracked unless a parameters
  file says otherwise), :data:`DEFAULT_ACQUIRE_S`, :data:`DEFAULT_HORIZONS_S`,
  :data:`DEFAULT_SKIP_S` and the leads an evaluation scores (:func:`scored_horizons_s`);
- the model: the preset or the parameters file, then the options given (:func:`model_from_options`);
  the setpoint method runs at a fixed frequency and acquires nothing; a breathing model without
  a respiratory frequency acquires it;
- the fundamentals a run starts with (:func:`frequency_policy`) and its static states
  (:func:`structure_policy`), from the data;
- how many measurement markers a recording will have before it is tracked
  (:func:`planned_measurement_count`), and the app's rule for a few markers;
- checks of the model against the data's frame times (:func:`check_against_data`).

:class:`estimator.ModelParams` keeps the estimator's own defaults (the paper's: one fixed
fundamental), which its API and tests use; what a *run* defaults to differs only in
:data:`DEFAULT_FREQUENCY` and the data-dependent choices above, all made here.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.units import hz_to_rad_s, rad_s_to_hz
from estimator import PAPER_N_MEASUREMENT, PRESETS, ModelParams, dominant_omega
from estimator.points.model import PointModel, is_point_params

from .geometry import marker_geometry

__all__ = ["RunOptions", "InputFacts", "RunPlan", "resolve_plan", "model_from_options", "frequency_policy",
           "structure_policy", "check_against_data", "planned_measurement_count", "scored_horizons_s",
           "params_mapping", "read_params", "read_point_params", "with_user_changes", "for_fit", "after_fit",
           "DEFAULT_FREQUENCY", "DEFAULT_ACQUIRE_S", "DEFAULT_HORIZONS_S",
           "DEFAULT_SKIP_S", "SCORED_HORIZONS_S"]

#: A run's fundamentals: tracked by the filter (``ModelParams.frequency``), unless a parameters
#: file or the user says otherwise.
DEFAULT_FREQUENCY = "track"
#: Seconds of measurements in which the fundamentals are found when none is given.
DEFAULT_ACQUIRE_S = 6.0
#: Leads of a run's ``ahead_mm`` when none are asked for, s.
DEFAULT_HORIZONS_S = (0.05, 0.1, 0.2)
#: Leads an evaluation scores after one frame period, s (:func:`scored_horizons_s`).
SCORED_HORIZONS_S = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5)
#: The filter's start-up that an evaluation or a sweep does not score, s.
DEFAULT_SKIP_S = 3.0


def scored_horizons_s(dt_s: float) -> tuple[float, ...]:
    """The leads an evaluation scores: one frame period ``dt_s``, then :data:`SCORED_HORIZONS_S` beyond it."""
    return (float(dt_s),) + tuple(h for h in SCORED_HORIZONS_S if h > dt_s + 1e-9)


@dataclass(frozen=True)
class RunOptions:
    """What the user asked for. ``None`` everywhere means "not said": the plan decides.

    Attributes
    ----------
    preset : str
        A name of :data:`estimator.PRESETS` (``"default"``: the estimator's defaults).
    params_path : str or None
        A parameters file (``membrane fit --params-out``): the whole model, instead of the preset.
    changes : dict
        :class:`estimator.ModelParams` fields the user set (``gate_probability="off"``: no gate).
    frequency : {'fixed', 'track'} or None
    omega_hz : float, 'auto' or None
        The cardiac fundamental's start (Hz), the measurements' spectral peak, or found by the plan.
    omega_resp_hz : float or None
    acquire_s : float, 'off' or None
    rest_offsets, frame_states : bool or None
    measurement_markers : tuple of int or None
    n_measurement : int or None
    seed : int
    horizons_s : tuple of float or None
    skip_s : float or None
    smooth : bool
    few_markers : bool
        The app's rule for tracks of few markers (a heart's): all but one measured (the one held
        out scores the predictions), and the preset's modes lowered to what the points support.
    surface : {'auto', 'markers', 'texture'}
        What a recording's tracker follows (``--surface``): auto reads ``membrane.surface`` and,
        where it is not said, looks at the images.
    points_xy : sequence of (x, y) or None
        Points of interest (``--points-xy``, mm), replacing a recording's ``points_xy_mm``.
    """

    preset: str = "default"
    params_path: str | None = None
    changes: dict = field(default_factory=dict)
    frequency: str | None = None
    omega_hz: float | str | None = None
    omega_resp_hz: float | None = None
    acquire_s: float | str | None = None
    rest_offsets: bool | None = None
    frame_states: bool | None = None
    measurement_markers: tuple | None = None
    n_measurement: int | None = None
    seed: int = 0
    horizons_s: tuple | None = None
    skip_s: float | None = None
    smooth: bool = True
    few_markers: bool = False
    surface: str = "auto"
    points_xy: object = None


#: What ``--surface`` may say.
SURFACE_OPTIONS = ("auto", "markers", "texture")


@dataclass(frozen=True, eq=False)
class InputFacts:
    """What the plan needs to know of the input.

    Attributes
    ----------
    kind : {'recording', 'tracks'}
    t_s : ndarray
        Frame times.
    rimless : bool
        Tracks without a membrane frame (a heart's): their plane is fitted to the markers.
    hint_hz : float or None
        A recording's ``excitation_hz`` (a starting guess).
    n_markers : int or None
        Markers in tracks (None for a recording before tracking).
    measured_mm : ndarray or None
        Tracks' measured deflections (F, n_markers), for ``omega_hz='auto'``.
    """

    kind: str
    t_s: np.ndarray
    rimless: bool = False
    hint_hz: float | None = None
    n_markers: int | None = None
    measured_mm: np.ndarray | None = None

    @classmethod
    def of_recording(cls, rec) -> "InputFacts":
        """The facts of a :class:`vision.recording.Recording`."""
        return cls("recording", np.asarray(rec.t, float), rimless=False, hint_hz=rec.meta.excitation_hz)

    @classmethod
    def of_tracks(cls, tracks, geometry=None) -> "InputFacts":
        """The facts of :class:`formats.Tracks` (``geometry``: its :func:`app.pipeline.marker_geometry`)."""
        if geometry is None:
            geometry = marker_geometry(tracks)
        return cls("tracks", np.asarray(tracks.t, float), rimless=geometry.rimless, n_markers=tracks.n_markers,
                   measured_mm=geometry.measured_mm)

    @classmethod
    def of(cls, source, geometry=None) -> "InputFacts":
        """The facts of a recording or of tracks (:meth:`of_recording`, :meth:`of_tracks`)."""
        return cls.of_recording(source) if is_recording(source) else cls.of_tracks(source, geometry)


def is_recording(source) -> bool:
    """Whether ``source`` is a :class:`vision.recording.Recording` (images), not :class:`formats.Tracks`."""
    return hasattr(source, "iter_gray")


@dataclass(frozen=True)
class RunPlan:
    """A run, resolved: the model it runs and what it measures, predicts and scores.

    Attributes
    ----------
    model : estimator.ModelParams
        Final: frequencies, acquisition and static states decided.
    measurement_markers : tuple of int or None
        Explicit measurement markers, else ``n_measurement`` of them at random with ``seed``.
    n_measurement : int or None
    seed : int
    horizons_s : tuple of float
        Leads of the results' ``ahead_mm``.
    skip_s : float
        Start-up an evaluation does not score.
    smooth : bool
        Also the RTS-smoothed deflection.
    surface : {'auto', 'markers', 'texture'}
    points_xy : tuple of (x, y) or None
        Recordings: what the tracker follows, and the points of interest given on the command line.
    """

    model: ModelParams
    measurement_markers: tuple | None = None
    n_measurement: int | None = None
    seed: int = 0
    horizons_s: tuple = DEFAULT_HORIZONS_S
    skip_s: float = DEFAULT_SKIP_S
    smooth: bool = True
    surface: str = "auto"
    points_xy: object = None

    @property
    def selection(self) -> dict:
        """The measurement selection as keyword arguments of :func:`app.pipeline.run_tracks`."""
        return dict(measurement_markers=self.measurement_markers, n_measurement=self.n_measurement, seed=self.seed)

    @property
    def vision(self) -> dict:
        """What a recording's tracker follows, as keyword arguments of :func:`app.pipeline.run_recording`."""
        return dict(surface=self.surface, points_xy=self.points_xy)


def model_from_options(opts: RunOptions) -> ModelParams:
    """The model before the data are seen: the preset, or the parameters file, then the options
    given; the run's frequency default (:data:`DEFAULT_FREQUENCY`), the setpoint method's fixed
    frequency, and the acquisition a breathing model needs."""
    if opts.preset not in PRESETS:
        raise ValueError(f"unknown preset {opts.preset!r}; expected one of {sorted(PRESETS)}")
    if opts.params_path and opts.preset != "default":
        raise ValueError(f"--preset {opts.preset} and --params {opts.params_path} both give the whole model: give one "
                         "of them (options given beside --params override it)")
    base = read_params(opts.params_path) if opts.params_path else ModelParams(**PRESETS[opts.preset])
    changes = {k: v for k, v in dict(opts.changes).items() if v is not None}
    if changes.get("gate_probability") == "off":
        changes["gate_probability"] = None
    if opts.omega_resp_hz is not None:
        if not (isinstance(opts.omega_resp_hz, (int, float)) and math.isfinite(opts.omega_resp_hz)
                and opts.omega_resp_hz > 0):
            raise ValueError(f"--omega-resp-hz must be > 0 Hz, got {opts.omega_resp_hz}")
        changes["omega_resp"] = hz_to_rad_s(opts.omega_resp_hz)
    frequency = opts.frequency if opts.frequency is not None else (
        DEFAULT_FREQUENCY if not opts.params_path else base.frequency)
    method = changes.get("method", base.method)
    if method == "setpoint":
        if opts.frequency == "track":
            raise ValueError("--frequency track needs --method augmented (the setpoint method fits one series at a "
                             "fixed frequency)")
        frequency = "fixed"
    changes["frequency"] = frequency
    n_tr, n_sb = changes.get("n_tr", base.n_tr), changes.get("n_sb", base.n_sb)
    if (n_tr or n_sb) and changes.get("omega_resp", base.omega_resp) is None and base.acquire_s is None:
        if opts.acquire_s == "off" or method == "setpoint":
            raise ValueError(f"--n-tr {n_tr} / --n-sb {n_sb} need the respiratory fundamental: give "
                             "--omega-resp-hz, or let it be found in the measurements (not --acquire-s off)")
        changes["acquire_s"] = float(opts.acquire_s or DEFAULT_ACQUIRE_S)   # frequency_policy decides it again
    return with_user_changes(base, changes)


def planned_measurement_count(measurement_markers=None, n_measurement: int | None = None,
                              n_markers: int | None = None) -> int:
    """How many measurement markers a run will have: the explicit ones, ``n_measurement``, or
    the paper's :data:`estimator.PAPER_N_MEASUREMENT` (all of ``n_markers`` if fewer)."""
    if measurement_markers:
        return len(measurement_markers)
    n = n_measurement or PAPER_N_MEASUREMENT
    return n if n_markers is None else min(n, n_markers)


def resolve_plan(opts: RunOptions, facts: InputFacts, *, log=print) -> RunPlan:
    """The run plan of ``opts`` on the input described by ``facts``: the one function every
    caller resolves a run with (see the module docstring for the policies)."""
    model = model_from_options(opts)
    n_measurement = opts.n_measurement
    if facts.kind == "recording":
        # before the vision stage: a model with more modes than points cannot be built
        n_meas = planned_measurement_count(opts.measurement_markers, opts.n_measurement)
        if model.n_ef > n_meas:
            raise ValueError(f"M={model.M}, N={model.N} has N_EF = {model.n_ef} eigenfunctions, more than the {n_meas} "
                             "measurement (collocation) points: lower M or N, or measure more points")
        if opts.changes.get("radius_margin") is not None:
            log("note: --radius-margin is for tracks without a membrane frame; a recording's rim gives the radius "
                "(ignored)")
    elif opts.few_markers and facts.n_markers is not None:
        if opts.measurement_markers is None and n_measurement is None and facts.n_markers <= PAPER_N_MEASUREMENT:
            n_measurement = max(facts.n_markers - 1, 1)  # one marker held out, so that predictions can be scored
            log(f"note: {facts.n_markers} markers: {n_measurement} measurement markers and one held out "
                "(--n-measurement)")
        n_meas = planned_measurement_count(opts.measurement_markers, n_measurement, facts.n_markers)
        given = {k for k, v in opts.changes.items() if v is not None}
        if opts.params_path is None and not given & {"M", "N"} and model.n_ef > n_meas:
            # the preset's modes need more collocation points than these tracks have (a heart's few points)
            model = model.replace(M=1, N=1 if n_meas >= 3 else 0)
            log(f"note: {n_meas} measurement markers are too few for the preset's modes: M = {model.M}, N = {model.N} "
                "(--M, --N or --params choose others)")
    from_file = bool(opts.params_path)
    if not from_file or opts.rest_offsets is not None or opts.frame_states is not None:
        model = structure_policy(model, rimless=facts.rimless and not from_file, rest_offsets=opts.rest_offsets,
                                 frame_states=opts.frame_states)
    acquire = None if opts.acquire_s == "off" else (opts.acquire_s or DEFAULT_ACQUIRE_S)
    if model.method == "setpoint":
        acquire = None
    model = frequency_policy(model, opts.omega_hz, hint_hz=facts.hint_hz, acquire_s=acquire, t=facts.t_s,
                             measured=facts.measured_mm, from_file=from_file, log=log)
    check_against_data(model, facts.t_s, log=log)
    horizons = DEFAULT_HORIZONS_S if opts.horizons_s is None else tuple(float(h) for h in opts.horizons_s)
    skip = DEFAULT_SKIP_S if opts.skip_s is None else float(opts.skip_s)
    markers = None if opts.measurement_markers is None else tuple(int(i) for i in opts.measurement_markers)
    if opts.surface not in SURFACE_OPTIONS:
        raise ValueError(f"--surface must be one of {', '.join(SURFACE_OPTIONS)}, got {opts.surface!r}")
    points = None if opts.points_xy is None else tuple(tuple(float(v) for v in row) for row in opts.points_xy)
    return RunPlan(model, markers, n_measurement, int(opts.seed), horizons, skip, bool(opts.smooth), opts.surface,
                   points)


def frequency_policy(model: ModelParams, omega_option=None, *, hint_hz: float | None = None,
                     acquire_s: float | None = None, t: np.ndarray | None = None, measured: np.ndarray | None = None,
                     from_file: bool = False, log=print) -> ModelParams:
    """The fundamentals a run starts with: the one place this is decided.

    ``omega_option`` is the user's choice: a frequency in Hz, ``'auto'`` or None.

    - a frequency: the cardiac fundamental starts there (and is tracked from there when
      ``model.frequency`` is ``'track'``); no acquisition;
    - ``'auto'``: the spectral peak of the whole measured deflections ``measured`` at times
      ``t`` (:func:`estimator.dominant_omega`); no acquisition;
    - None: with a parameters file (``from_file``), its fundamentals as they are; else they are
      found in the first ``acquire_s`` seconds of measurements (causally; None: not at all),
      the filter starting from the recording's ``excitation_hz`` hint, else the model's.
    """
    if omega_option is not None and omega_option != "auto":
        return model.replace(omega=hz_to_rad_s(float(omega_option)), acquire_s=None)
    if omega_option == "auto":
        if measured is None:
            raise ValueError("--omega-hz auto needs measurements (a tracks file); a recording's fundamentals are "
                             "found in its first seconds by default")
        omega = dominant_omega(t, measured)
        log(f"--omega-hz auto: {rad_s_to_hz(omega):.4f} Hz (the measurements' spectral peak)")
        return model.replace(omega=omega, acquire_s=None)
    if from_file:
        return model
    if hint_hz is not None:
        log(f"excitation frequency {hint_hz:g} Hz from recording.json (a starting guess)")
        model = model.replace(omega=hz_to_rad_s(float(hint_hz)))
    if acquire_s is not None and model.method == "augmented":
        model = model.replace(acquire_s=float(acquire_s))
    return model


def check_against_data(model: ModelParams, t: np.ndarray, *, log=print) -> None:
    """Cheap checks of a model against the data's frame times, before any work: a fundamental
    above the Nyquist frequency is an error; harmonics above it are said (they alias)."""
    if t.size < 2:
        return
    nyquist = 0.5 / float(np.median(np.diff(t)))
    for name, om, n in (("cardiac", model.omega, model.n_tp), ("respiratory", model.omega_resp, model.n_tr)):
        if om is None or (name == "respiratory" and not model.respiratory):
            continue
        f = rad_s_to_hz(om)
        if f >= nyquist:
            raise ValueError(f"the {name} frequency {f:g} Hz is at or above the Nyquist frequency {nyquist:g} Hz of "
                             "these frames: it cannot be seen in them")
        if n * f >= nyquist:
            log(f"note: {name} harmonics above {int(nyquist // f)} (of {n}) are above the Nyquist frequency "
                f"{nyquist:g} Hz and alias")


def structure_policy(model: ModelParams, *, rimless: bool, rest_offsets: bool | None = None,
                     frame_states: bool | None = None) -> ModelParams:
    """The static states a run's model has: the one place this is decided. Data without a rim
    (tracks without a membrane frame: a heart) get a rest offset per measurement marker (their
    rest positions are not on one plane). Data with one (a recording's rim found by vision, a
    tracks file's frame) get the residual frame states (an offset along the normal and two
    tilts): a rim plane found slightly off would otherwise add its offset to every deflection,
    which the membrane's modes (zero at the rim) cannot represent. The user's choice
    (True/False) wins over both."""
    changes = {}
    if rest_offsets is not None:
        changes["rest_offsets"] = bool(rest_offsets)
    elif rimless:
        changes["rest_offsets"] = True
    if frame_states is not None:
        changes["frame_states"] = bool(frame_states)
    elif not rimless:
        changes["frame_states"] = True
    return model.replace(**changes) if changes else model


def params_mapping(path):
    """The parameters mapping of a JSON file (what ``membrane fit --params-out`` writes: the model
    under ``"params"``, or the parameters at the top level); a clear error when it is not JSON."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: no such parameters file")
    try:
        data = json.loads(p.read_text())
    except (UnicodeDecodeError, ValueError) as e:        # JSONDecodeError, and a number beyond Python's limits
        raise ValueError(f"{p}: not valid JSON ({e})") from None
    except RecursionError:
        raise ValueError(f"{p}: nested too deeply to be a parameters file") from None
    if isinstance(data, dict) and isinstance(data.get("params"), dict):
        data = data["params"]
    return data


def read_params(path) -> ModelParams:
    """Membrane-model parameters from a JSON file (:func:`params_mapping`); a clear error for
    anything else, a point model included."""
    data = params_mapping(path)
    if is_point_params(data):
        raise ValueError(f"{path} holds a point model (membrane fit of tracks without a rim); it runs on tracks files "
                         "with membrane run / evaluate, not as a membrane model")
    return ModelParams.from_mapping(data, source=str(path))


def read_point_params(path) -> PointModel | None:
    """The point model of a parameters file, or None when the file holds a membrane model."""
    data = params_mapping(path)
    if not is_point_params(data):
        return None
    return PointModel.from_mapping(data, source=str(path))


#: A value set by hand stops the search that would otherwise set it: each field, and what it stops.
STOPS_SEARCH = {"omega": {"acquire_s": None}, "mu": {"identify_mu": False}}


def with_user_changes(model: ModelParams, changes: dict) -> ModelParams:
    """``model`` with the fields a user set by hand (``changes``, a mapping of
    :class:`estimator.ModelParams` fields; None: not set). A value set by hand stops its automatic
    search (:data:`STOPS_SEARCH`): a cardiac frequency is not acquired again, a ``mu`` is not
    identified, unless ``changes`` sets the search itself. The one home of this rule: the command
    line and sweeps (through :func:`resolve_plan`) and the app's panel (with the fields its user
    moved) all come here."""
    out = {k: v for k, v in dict(changes).items() if v is not None}
    for name, stops in STOPS_SEARCH.items():
        if name in out:
            for k, v in stops.items():
                out.setdefault(k, v)
    return model.replace(**out) if out else model


def for_fit(model: ModelParams, omega_hz=None) -> ModelParams:
    """The model a fit starts from: its fundamentals fixed (a fit identifies a model, not a
    frequency tracker) and not acquired, at the median of a run's tracked cardiac frequency
    ``omega_hz`` (F, n_fund; Hz) where one is given. :func:`after_fit` takes it back."""
    start = model.replace(frequency="fixed", acquire_s=None)
    if omega_hz is not None:
        f = np.asarray(omega_hz, float)[:, 0]
        if np.isfinite(f).any():
            start = start.replace(omega=hz_to_rad_s(float(np.nanmedian(f))))
    return start


def after_fit(fitted: ModelParams, model: ModelParams) -> ModelParams:
    """A fitted model back in the frequency mode of the ``model`` the fit started from (tracked,
    if it was), its fitted fundamentals as the start (not acquired again)."""
    return fitted.replace(frequency=model.frequency, acquire_s=None)
