"""Fuzzing the public readers and the command line (hypothesis): whatever the file or the options,
the outcome is a valid result or a clear error (FormatError / ValueError naming the file, or the
CLI's exit code 2 with a message), never another exception or a hang."""

import io
import json
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from formats import FormatError, load_results, load_tracks, read_recording_meta

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

_values = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6), st.booleans(), st.text(max_size=5))
_shapes = st.lists(st.integers(0, 4), min_size=0, max_size=3).map(tuple)


@st.composite
def _arrays(draw):
    kind = draw(st.sampled_from(["f8", "f4", "i8", "bool", "U3", "c16"]))
    shape = draw(_shapes)
    n = int(np.prod(shape)) if shape else 1
    if kind in ("f8", "f4", "c16"):
        data = draw(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=n, max_size=n))
    elif kind == "i8":
        data = draw(st.lists(st.integers(-100, 100), min_size=n, max_size=n))
    elif kind == "bool":
        data = draw(st.lists(st.booleans(), min_size=n, max_size=n))
    else:
        data = draw(st.lists(st.text(max_size=3), min_size=n, max_size=n))
    return np.array(data, dtype=kind).reshape(shape)


_KEYS = ["t", "position_mm", "radius_mm", "membrane_center_mm", "membrane_normal", "membrane_x_axis", "prior_mm",
         "posterior_mm", "measured_mm", "is_measurement", "marker_xy_mm", "marker_rest_mm", "prior_std_mm",
         "horizons_s", "ahead_mm", "smoothed_mm", "omega_hz", "params_json", "junk"]


def _valid_tracks(F=5, M=3):
    rng = np.random.default_rng(0)
    return {"t": np.arange(F) / 10.0, "position_mm": rng.normal(0, 10, (F, M, 3))}


@FAST
@given(contents=st.dictionaries(st.sampled_from(_KEYS), _arrays(), max_size=6), start_valid=st.booleans())
def test_tracks_and_results_readers_on_arbitrary_npz(tmp_path, contents, start_valid):
    arrays = {**(_valid_tracks() if start_valid else {}), **contents}
    path = tmp_path / "f.npz"
    np.savez(path, **arrays)
    for reader in (load_tracks, load_results):
        try:
            out = reader(path)
        except (FormatError, ValueError) as e:
            assert str(path) in str(e) or "f.npz" in str(e), e
        else:
            assert out is not None


@FAST
@given(cut=st.integers(0, 400), flip=st.integers(0, 399))
def test_readers_on_damaged_files(tmp_path, cut, flip):
    buf = io.BytesIO()
    np.savez_compressed(buf, **_valid_tracks())
    data = bytearray(buf.getvalue())
    if flip < len(data):
        data[flip] ^= 0xFF
    path = tmp_path / "d.npz"
    path.write_bytes(bytes(data[: max(0, len(data) - cut)]))
    try:
        load_tracks(path)
    except (FormatError, ValueError) as e:
        assert "d.npz" in str(e)
    except zipfile.BadZipFile as e:                      # must not escape as such
        pytest.fail(f"BadZipFile escaped: {e}")


_META_KEYS = ["format_version", "fps", "frame_count", "left", "right", "calibration", "timestamps", "board",
              "membrane", "excitation_hz", "description", "image_size"]


@FAST
@given(meta=st.dictionaries(st.sampled_from(_META_KEYS), st.one_of(_values, st.dictionaries(
    st.sampled_from(["cols", "rows", "square_mm", "radius_mm", "marker_diameter_mm"]), _values, max_size=3)),
    max_size=8))
def test_recording_json_reader_on_arbitrary_json(tmp_path, meta):
    base = {"format_version": 1, "fps": 72, "frame_count": 3, "left": "left/{:06d}.png", "right": "right/{:06d}.png",
            "calibration": "calibration.yaml"}
    (tmp_path / "recording.json").write_text(json.dumps({**base, **meta}))
    try:
        read_recording_meta(tmp_path)
    except (FormatError, ValueError) as e:
        assert "recording.json" in str(e) or str(tmp_path) in str(e), e


_OPTIONS = ["--M", "--N", "--mu", "--d", "--rho", "--omega-hz", "--n-tp", "--n-te", "--sigma-w", "--sigma-v",
            "--sigma-theta", "--gate", "--n-measurement", "--seed", "--measurement-markers", "--horizons",
            "--radius-margin", "--max-gap-s", "--acquire-s", "--frequency", "--method", "--excitation", "--n-tr",
            "--omega-resp-hz", "--rest-offsets", "--smooth"]
_OPTION_VALUES = st.one_of(st.sampled_from(["nan", "inf", "-inf", "-1", "0", "1e308", "1e-308", "abc", "", "1,2",
                                            "auto", "off", "on", "track", "fixed", "setpoint", "modes", "3"]),
                           st.integers(-5, 40).map(str), st.floats(-1e3, 1e3, allow_nan=False).map(str))


@pytest.fixture(scope="module")
def small_tracks(tmp_path_factory):
    from .._cli_data import write_synthetic_tracks

    path = tmp_path_factory.mktemp("fuzz") / "tracks.npz"
    write_synthetic_tracks(path, F=40, n=12)
    return path


def _main_clearly(argv, capsys) -> int:
    """``membrane ARGV``'s exit code, checked: 0, or 2 with an error message and no traceback."""
    from app.cli import main

    try:
        code = main(argv)
    except SystemExit as e:                              # argparse: a usage error, exit code 2
        code = e.code
    err = capsys.readouterr().err
    assert code in (0, 2), (argv, err)
    if code == 2:
        assert "error" in err and "Traceback" not in err, (argv, err)
    return code


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(opts=st.lists(st.tuples(st.sampled_from(_OPTIONS), _OPTION_VALUES), max_size=4))
def test_cli_options_give_a_result_or_a_clear_error(small_tracks, tmp_path, opts, capsys):
    argv = ["run", str(small_tracks), "--out", str(tmp_path / "r.npz"), "--smooth", "off"]
    for k, v in opts:
        argv += [k, v]
    if _main_clearly(argv, capsys) == 0:
        from formats import load_results

        res = load_results(tmp_path / "r.npz")
        assert np.isfinite(res.posterior_mm).all()


_FIT_OPTIONS = _OPTIONS[:-1] + ["--train-until", "--objective", "--model", "--fit-horizons", "--free"]
_FIT_VALUES = st.one_of(_OPTION_VALUES, st.sampled_from(["innovations", "held-out-markers", "ahead", "points",
                                                         "membrane", "mu,d", "sigma_v_mm", "bogus"]))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(command=st.sampled_from(["evaluate", "fit"]),
       opts=st.lists(st.tuples(st.sampled_from(_FIT_OPTIONS), _FIT_VALUES), max_size=3))
def test_evaluate_and_fit_options_give_a_result_or_a_clear_error(small_tracks, tmp_path, command, opts, capsys):
    """Issue 25: options drawn across their declared range and outside it, on evaluate and fit:
    a result or a clear error, never a traceback."""
    argv = ([command, str(small_tracks), "--report", str(tmp_path / "rep"), "--skip", "0"] if command == "evaluate"
            else [command, str(small_tracks), "--params-out", str(tmp_path / "p.json"), "--max-evaluations", "2"])
    for k, v in opts:
        argv += [k, v]
    _main_clearly(argv, capsys)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(opts=st.lists(st.tuples(st.sampled_from(_OPTIONS[:-1] + ["--save-dir"]), _OPTION_VALUES), max_size=4))
def test_app_options_give_a_model_or_a_clear_error(small_tracks, opts, capsys):
    """Issue 25 on `membrane app`'s model options (issue 24 gave it run's): the app's input and
    model are resolved before anything is served, into a model the session accepts, or a clear
    error naming the problem, never a traceback."""
    from app.cli import app_model, build_parser
    from app.session import Selection, Session

    argv = ["app", str(small_tracks)]
    for k, v in opts:
        argv += [k, v]
    try:
        args = build_parser().parse_args(argv)
        path, model, n_meas = app_model(args)
    except SystemExit as e:                              # argparse: a usage error
        assert e.code == 2
        assert "error" in capsys.readouterr().err
        return
    except ValueError as e:
        assert str(e) and "Traceback" not in str(e)
        return
    try:
        session = Session(path, model, Selection(n_measurement=n_meas, seed=args.seed), log=lambda *a: None)
    except ValueError as e:                              # the model refused on these markers: named
        assert str(e)
        return
    assert np.isfinite(session.current.run.posterior_mm).all()


_SIM_OPTIONS = ["--seconds", "--seed", "--workers", "--preset"]
_SIM_VALUES = st.one_of(st.sampled_from(["nan", "inf", "-inf", "-1", "0", "1e308", "abc", "", "1,2", "paper", "drift",
                                         "3.5", "0.05", "4000", "2"]), st.integers(-5, 5).map(str))


@pytest.mark.slow
@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(opts=st.lists(st.tuples(st.sampled_from(_SIM_OPTIONS), _SIM_VALUES), max_size=3))
def test_simulate_options_give_a_recording_or_a_clear_error(tmp_path_factory, opts, capsys):
    """Issue 25 on `membrane simulate`: a recording or a clear error. A valid length the draw gives
    (0.1 to 3600 s) is replaced by 0.05 s, to keep the renders short; invalid ones are kept."""
    given = dict(opts)
    try:
        seconds = float(given.get("--seconds", "20"))
    except ValueError:
        seconds = None
    if seconds is not None and np.isfinite(seconds) and 0.1 < seconds <= 3600:
        given["--seconds"] = "0.05"                      # a valid length: keep the render short
    if "--seconds" not in given:
        given["--seconds"] = "0.05"
    out = tmp_path_factory.mktemp("sim") / "rec"
    argv = ["simulate", "--out", str(out)]
    for k, v in given.items():
        argv += [k, v]
    if _main_clearly(argv, capsys) == 0:
        from vision.recording import Recording

        rec = Recording(out)
        assert rec.n_frames >= 2 and rec.truth is not None


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if v != v else ("inf" if v == float("inf") else "-inf" if v == -float("inf") else repr(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(v)


_SPEC_KEYS = ["inputs", "horizons_s", "skip_s", "n_measurement", "seed", "task", "junk"]
_SETTING_KEYS = ["M", "N", "mu", "sigma_w", "sigma_v_mm", "omega_hz", "method", "frequency", "fitted", "n", "n_tp",
                 "frame_states", "bogus"]
_scalars = st.one_of(st.integers(-3, 12), st.floats(allow_nan=True, allow_infinity=True, width=32),
                     st.sampled_from(["*.npz", "augmented", "setpoint", "track", "run", "fit", "", "x"]), st.booleans())
_tvalues = st.one_of(_scalars, st.lists(_scalars, max_size=3),
                     st.dictionaries(st.sampled_from(["uniform", "log_uniform", "choice"]),
                                     st.lists(_scalars, max_size=3), max_size=1))


@FAST
@given(top=st.dictionaries(st.sampled_from(_SPEC_KEYS), _tvalues, max_size=5),
       grid=st.dictionaries(st.sampled_from(_SETTING_KEYS), _tvalues, max_size=3),
       rnd=st.dictionaries(st.sampled_from(_SETTING_KEYS), _tvalues, max_size=3),
       fit=st.dictionaries(st.sampled_from(["free", "train_until", "objective", "max_evaluations", "junk"]), _tvalues,
                           max_size=2))
def test_sweep_specs_are_read_or_refused_naming_the_file(tmp_path, top, grid, rnd, fit):
    """Issue 25 on `membrane sweep`'s spec: any TOML document of its keys (values of any type, in
    and out of range) is a checked SweepSpec or a ValueError naming the spec, before any task."""
    from app.sweep import SweepSpec, read_spec

    from .._cli_data import write_synthetic_tracks

    write_synthetic_tracks(tmp_path / "a.npz", F=20, n=12) if not (tmp_path / "a.npz").exists() else None
    text = "".join(f"{k} = {_toml_value(v)}\n" for k, v in top.items())
    for name, table in (("grid", grid), ("random", rnd), ("fit", fit)):
        if table:
            text += f"[{name}]\n" + "".join(f"{k} = {_toml_value(v)}\n" for k, v in table.items())
    path = tmp_path / "spec.toml"
    path.write_text(text)
    try:
        spec = read_spec(path, max_tasks=200)
    except ValueError as e:
        assert "spec.toml" in str(e), e
    else:
        assert isinstance(spec, SweepSpec) and spec.inputs and spec.settings


_DAMAGE = st.one_of(st.none(), _values, st.lists(_values, max_size=3), st.dictionaries(st.text(max_size=3), _values,
                                                                                       max_size=2))


@pytest.mark.slow
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(command=st.sampled_from(["track", "calibrate"]),
       damage=st.dictionaries(st.sampled_from(_META_KEYS), _DAMAGE, min_size=1, max_size=2))
def test_track_and_calibrate_on_a_damaged_recording_json(short_recording, tmp_path_factory, command, damage, capsys):
    """Issue 25 on `membrane track` / `calibrate`: a copy of a recording whose recording.json has
    keys replaced by values of any type: tracks (or a calibration), or a clear error (exit 2), never
    a traceback; the copy's files are never changed by the command's failure."""
    import shutil

    rec = tmp_path_factory.mktemp("damaged") / "rec"
    shutil.copytree(short_recording, rec)
    meta = json.loads((rec / "recording.json").read_text())
    meta.update(damage)
    (rec / "recording.json").write_text(json.dumps(meta))
    before = (rec / "recording.json").read_bytes()
    out = tmp_path_factory.mktemp("out")
    argv = (["track", str(rec), "--out", str(out / "t.npz")] if command == "track"
            else ["calibrate", str(rec), "--out", str(out / "cal.yaml")])
    _main_clearly(argv, capsys)
    assert (rec / "recording.json").read_bytes() == before


_EXPORT_OPTIONS = ["--every", "--seconds", "--images", "--color-by", "--exaggerate"]
_EXPORT_VALUES = st.one_of(st.sampled_from(["nan", "inf", "-1", "0", "1", "3", "0.2", "1e308", "abc", "", "on", "off",
                                            "std", "error", "deflection", "51", "50"]), st.integers(-2, 60).map(str))


@pytest.mark.slow
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(opts=st.lists(st.tuples(st.sampled_from(_EXPORT_OPTIONS), _EXPORT_VALUES), max_size=3))
def test_export_options_give_an_export_or_a_clear_error(short_recording, tmp_path_factory, opts, capsys):
    """Issue 25 on `membrane export`: its options in and out of range give a playback (0.3 s of it)
    or a clear error before the recording is tracked."""
    given = dict(opts)
    given.setdefault("--seconds", "0.3")
    try:
        if float(given["--seconds"]) > 0.3:
            given["--seconds"] = "0.3"                  # a valid length: keep the export short
    except ValueError:
        pass
    out = tmp_path_factory.mktemp("export") / "out"
    argv = ["export", str(short_recording), "--out", str(out)]
    for k, v in given.items():
        argv += [k, v]
    if _main_clearly(argv, capsys) == 0:
        assert (out / "index.html").is_file() and (out / "membrane.viser").stat().st_size > 0


_SWEEP_OPTIONS = ["--workers", "--max-tasks", "--scheduler"]
_SWEEP_VALUES = st.one_of(st.sampled_from(["0", "-1", "1", "2", "1000", "abc", "", "1e9", "bogus", "host:", "3.5"]),
                          st.integers(-2, 12).map(str))


@pytest.mark.slow
@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(opts=st.lists(st.tuples(st.sampled_from(_SWEEP_OPTIONS), _SWEEP_VALUES), max_size=2))
def test_sweep_options_give_a_table_or_a_clear_error(tmp_path_factory, opts, capsys):
    """Issue 25 on `membrane sweep`'s own options: a table or a clear error (a malformed scheduler
    address at once; none that needs the 10 s connect timeout is drawn)."""
    from .._cli_data import write_synthetic_tracks

    d = tmp_path_factory.mktemp("sweepfuzz")
    write_synthetic_tracks(d / "a.npz", F=30, n=12)
    (d / "spec.toml").write_text('inputs = ["a.npz"]\nn_measurement = 8\n[grid]\nM = [1]\nN = [0]\n')
    argv = ["sweep", str(d / "spec.toml"), "--out", str(d / "out")]
    for k, v in opts:
        argv += [k, v]
    if _main_clearly(argv, capsys) == 0:
        assert (d / "out" / "results.csv").is_file()
