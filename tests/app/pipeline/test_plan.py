"""The run plan (app.pipeline.plan): each policy, stated as a rule, checked on inputs built from
known facts, and the callers (the command, sweeps) resolving the same options to the same plan."""

import argparse
import json
import math

import numpy as np
import pytest

from app.cli import build_parser, run_options
from app.pipeline import (
    DEFAULT_ACQUIRE_S,
    DEFAULT_HORIZONS_S,
    DEFAULT_SKIP_S,
    InputFacts,
    RunOptions,
    frequency_policy,
    marker_geometry,
    model_from_options,
    read_params,
    resolve_plan,
    scored_horizons_s,
)
from app.sweep import setting_options
from estimator import PAPER_N_MEASUREMENT, PRESETS, ModelParams

from ...conftest import synthetic_tracks

QUIET = lambda *a: None  # noqa: E731
T = np.arange(0, 10, 1 / 72)


def recording(hint_hz=0.8):
    return InputFacts("recording", T, rimless=False, hint_hz=hint_hz)


def heart(n_markers=4):
    return InputFacts("tracks", T, rimless=True, n_markers=n_markers)


def test_a_recording_with_nothing_said_tracks_acquires_and_has_frame_states():
    plan = resolve_plan(RunOptions(), recording(0.8), log=QUIET)
    m = plan.model
    assert m.frequency == "track" and m.acquire_s == DEFAULT_ACQUIRE_S
    assert m.omega == pytest.approx(2 * math.pi * 0.8)           # the recording's hint is the start
    assert m.frame_states and not m.rest_offsets
    assert plan.horizons_s == DEFAULT_HORIZONS_S and plan.skip_s == DEFAULT_SKIP_S and plan.smooth
    # everything else is the estimator's own default
    assert m.replace(frequency="fixed", acquire_s=None, omega=ModelParams().omega, frame_states=False) == ModelParams()


def test_tracks_without_a_rim_get_rest_offsets_and_no_frame_states():
    m = resolve_plan(RunOptions(), heart(40), log=QUIET).model
    assert m.rest_offsets and not m.frame_states and m.acquire_s == DEFAULT_ACQUIRE_S


def test_a_given_frequency_means_no_acquisition_and_the_user_structure_wins():
    m = resolve_plan(RunOptions(omega_hz=1.25, frame_states=False, acquire_s="off"), recording(), log=QUIET).model
    assert m.omega == pytest.approx(2 * math.pi * 1.25) and m.acquire_s is None and not m.frame_states


def test_the_setpoint_method_runs_at_a_fixed_frequency_and_acquires_nothing():
    m = resolve_plan(RunOptions(changes={"method": "setpoint"}, frame_states=False), recording(), log=QUIET).model
    assert m.method == "setpoint" and m.frequency == "fixed" and m.acquire_s is None
    with pytest.raises(ValueError, match="--frequency track needs --method augmented"):
        model_from_options(RunOptions(changes={"method": "setpoint"}, frequency="track"))


def test_a_breathing_model_without_its_frequency_acquires_it_or_is_refused():
    m = model_from_options(RunOptions(changes={"n_tr": 2}))
    assert m.acquire_s == DEFAULT_ACQUIRE_S and m.respiratory
    with pytest.raises(ValueError, match="need the respiratory fundamental"):
        model_from_options(RunOptions(changes={"n_tr": 2}, acquire_s="off"))
    m = model_from_options(RunOptions(changes={"n_tr": 2}, omega_resp_hz=0.25))
    assert m.omega_resp == pytest.approx(2 * math.pi * 0.25)


def test_a_parameters_file_is_the_whole_model(tmp_path):
    p = tmp_path / "fitted.json"
    p.write_text(json.dumps({"params": {"M": 1, "N": 1, "mu": 300.0, "frequency": "fixed"}}))
    m = resolve_plan(RunOptions(params_path=str(p)), recording(), log=QUIET).model
    assert m == ModelParams(M=1, N=1, mu=300.0)                   # no frequency, acquisition or structure added
    m = resolve_plan(RunOptions(params_path=str(p), changes={"mu": 500.0}), recording(), log=QUIET).model
    assert m.mu == 500.0 and m.M == 1
    with pytest.raises(ValueError, match="both give the whole model"):
        model_from_options(RunOptions(params_path=str(p), preset="paper"))


def test_a_recording_refuses_more_modes_than_planned_measurement_points():
    with pytest.raises(ValueError, match="more than the 5 measurement"):
        resolve_plan(RunOptions(changes={"M": 3, "N": 3}, n_measurement=5), recording(), log=QUIET)


def test_the_apps_rule_for_a_few_markers():
    plan = resolve_plan(RunOptions(few_markers=True), heart(4), log=QUIET)
    assert plan.n_measurement == 3 and (plan.model.M, plan.model.N) == (1, 1)
    plan = resolve_plan(RunOptions(few_markers=True), heart(3), log=QUIET)
    assert plan.n_measurement == 2 and (plan.model.M, plan.model.N) == (1, 0)
    plan = resolve_plan(RunOptions(few_markers=True), heart(PAPER_N_MEASUREMENT + 10), log=QUIET)
    assert plan.n_measurement is None and (plan.model.M, plan.model.N) == (ModelParams().M, ModelParams().N)
    plan = resolve_plan(RunOptions(few_markers=True, changes={"M": 2}), heart(4), log=QUIET)
    assert plan.model.M == 2                                       # the user's order is kept


def test_scored_horizons_start_at_one_frame_period():
    assert scored_horizons_s(1 / 72) == (1 / 72, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5)
    assert scored_horizons_s(0.1) == (0.1, 0.2, 0.3, 0.4, 0.5)


def _cli_options(*argv):
    args = build_parser().parse_args(["run", "in.npz", "--out", "out.npz", *argv])
    return run_options(args)


def test_the_command_and_a_sweep_resolve_the_same_options_to_the_same_plan():
    for argv, setting in (((), {}), (("--mu", "800", "--sigma-v", "0.2"), {"mu": 800.0, "sigma_v_mm": 0.2}),
                          (("--omega-hz", "1.1"), {"omega_hz": 1.1}),
                          (("--frequency", "fixed", "--frame-states", "off"), {"frequency": "fixed",
                                                                               "frame_states": False})):
        for facts in (recording(), heart(40)):
            a = resolve_plan(_cli_options(*argv), facts, log=QUIET)
            b = resolve_plan(setting_options(setting), facts, log=QUIET)
            assert a.model == b.model, (argv, setting)


def test_the_presets_are_the_estimators():
    for name in PRESETS:
        args = argparse.Namespace(**vars(build_parser().parse_args(["run", "x", "--out", "y", "--preset", name])))
        assert model_from_options(run_options(args)).replace(frequency="fixed") == ModelParams(**PRESETS[name])


def test_excitation_frequency_policy():
    quiet = lambda *a: None  # noqa: E731
    base = ModelParams(frequency="track")
    m = frequency_policy(base, 1.5, hint_hz=0.7, acquire_s=6.0, log=quiet)     # the option wins: a start, no search
    assert m.omega == pytest.approx(2 * math.pi * 1.5) and m.acquire_s is None
    m = frequency_policy(base, None, hint_hz=0.7, acquire_s=6.0, log=quiet)    # else found, from the hint
    assert m.omega == pytest.approx(2 * math.pi * 0.7) and m.acquire_s == 6.0
    m = frequency_policy(base, None, acquire_s=None, log=quiet)                 # nothing: the model as it is
    assert m == base
    fitted = base.replace(omega=9.0)
    assert frequency_policy(fitted, None, hint_hz=0.7, acquire_s=6.0, from_file=True, log=quiet) == fitted
    tracks, _, _, _ = synthetic_tracks()
    geo = marker_geometry(tracks)
    m = frequency_policy(base, "auto", t=tracks.t, measured=geo.measured_mm, log=quiet)
    assert m.omega / (2 * math.pi) == pytest.approx(0.9, rel=0.02) and m.acquire_s is None
    with pytest.raises(ValueError, match="needs measurements"):
        frequency_policy(base, "auto", log=quiet)


def test_params_file_is_read_and_checked(tmp_path):
    (tmp_path / "p.json").write_text('{"params": {"M": 1, "N": 1, "mu": 300.0}, "log_likelihood": -5.0}')
    assert read_params(tmp_path / "p.json") == ModelParams(M=1, N=1, mu=300.0)
    (tmp_path / "q.json").write_text('{"M": 2, "tension": 1}')
    with pytest.raises(ValueError, match=r"q.json: unknown model parameters \['tension'\]"):
        read_params(tmp_path / "q.json")
    (tmp_path / "r.json").write_text('{"mu": NaN}')
    with pytest.raises(ValueError, match="r.json: mu must be"):
        read_params(tmp_path / "r.json")
    (tmp_path / "s.json").write_text('{not json')
    with pytest.raises(ValueError, match="s.json: not valid JSON"):
        read_params(tmp_path / "s.json")
    with pytest.raises(ValueError, match="no such parameters file"):
        read_params(tmp_path / "absent.json")


def test_a_value_set_by_hand_stops_its_search_on_every_route():
    """The plan's rule (with_user_changes), as the command line, the panel and sweeps reach it: a mu
    set by hand is not identified, a cardiac frequency set by hand is not acquired, unless the
    search itself is set too; a model left alone keeps both searches."""
    from app.pipeline import InputFacts, RunOptions, resolve_plan, with_user_changes

    facts = InputFacts("tracks", np.arange(0, 10, 1 / 72))
    assert resolve_plan(RunOptions(), facts, log=lambda *a: None).model.identify_mu is True
    assert resolve_plan(RunOptions(changes={"mu": 1500.0}), facts, log=lambda *a: None).model.identify_mu is False
    kept = resolve_plan(RunOptions(changes={"mu": 1500.0, "identify_mu": True}), facts, log=lambda *a: None).model
    assert kept.identify_mu is True and kept.mu == 1500.0
    base = ModelParams(acquire_s=6.0)
    moved = with_user_changes(base, {"omega": 2 * np.pi * 1.3, "d": None})
    assert moved.acquire_s is None and moved.omega == pytest.approx(2 * np.pi * 1.3) and moved.d == base.d
    assert with_user_changes(base, {"d": 0.2}).acquire_s == 6.0


def test_a_fit_runs_at_fixed_fundamentals_and_its_model_keeps_the_mode():
    from app.pipeline import after_fit, for_fit

    model = ModelParams(frequency="track", acquire_s=6.0, omega=2 * np.pi)
    omega_hz = np.array([[1.1], [np.nan], [1.3], [1.2]])
    start = for_fit(model, omega_hz)
    assert start.frequency == "fixed" and start.acquire_s is None
    assert start.omega == pytest.approx(2 * np.pi * 1.2)                  # the tracked frequency's median
    assert for_fit(model).omega == model.omega
    back = after_fit(start.replace(mu=1234.0), model)
    assert back.frequency == "track" and back.acquire_s is None and back.mu == 1234.0
