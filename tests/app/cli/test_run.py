"""``membrane run`` and ``membrane evaluate`` end to end (app/cli/run.py): valid results, the heart
phantom, a recording without calibration or truth, the frequency hint, clear errors and warnings."""

import json

import numpy as np
import pytest

from app.cli import main
from formats import load_results

from ..._cli_data import write_synthetic_tracks as _synthetic_tracks
from ...conftest import HEART_PHANTOM


def _copy_without(src, dst, *names):
    import shutil

    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(*names))
    return dst


def test_run_writes_valid_results(tmp_path, validate_format, capsys):
    u, frame = _synthetic_tracks(tmp_path / "tracks.npz")
    out = tmp_path / "results.npz"
    assert main(["run", str(tmp_path / "tracks.npz"), "--out", str(out), "--horizons", "0,0.1",
                 "--excitation", "modes", "--sigma-w", "0.1"]) == 0
    validate_format(out)
    res = load_results(out)
    assert res.is_measurement.sum() == 30 and res.ahead_mm.shape == (2, 300, 40)
    # measured deflections are the truth where present (exact geometry, no noise), in the frame the
    # results report: the tracks' frame moved by the residual frame states (here about 1e-6 mm)
    seen = np.isfinite(res.measured_mm)
    assert np.abs(res.frame.center_mm - frame.center_mm).max() < 1e-4
    xy = frame.to_membrane(res.marker_rest_mm)[0]
    truth_in_reported = res.frame.to_membrane(frame.to_world(np.broadcast_to(xy, u.shape + (2,)), u))[1]
    np.testing.assert_allclose(res.measured_mm[seen], truth_in_reported[seen], atol=1e-9)
    np.testing.assert_allclose(res.measured_mm[seen], u[seen], atol=1e-4)
    held = ~res.is_measurement
    err = np.abs(res.prior_mm[150:, held] - u[150:, held])
    assert err.mean() < 0.1
    np.testing.assert_allclose(res.ahead_mm[0], res.posterior_mm)  # zero horizon is the posterior
    assert json.loads(res.params_json)["M"] == 3
    assert "held out" in capsys.readouterr().out


def test_heart_phantom_runs_with_one_mode(tmp_path, validate_format):
    if not HEART_PHANTOM.is_file():
        pytest.fail(f"heart-phantom data absent at {HEART_PHANTOM} (set MEMBRANE_SHARED)")
    out = tmp_path / "hp.npz"
    assert main(["run", str(HEART_PHANTOM), "--out", str(out), "--M", "1", "--N", "1",
                 "--measurement-markers", "1,2,3"]) == 0
    validate_format(out)
    res = load_results(out)
    assert res.is_measurement.tolist() == [False, True, True, True]
    assert np.all(np.isfinite(res.prior_mm))


def test_clear_errors(tmp_path, capsys):
    _synthetic_tracks(tmp_path / "tracks.npz", F=20)
    args = ["run", str(tmp_path / "tracks.npz"), "--out", str(tmp_path / "r.npz")]
    assert main(args + ["--n-measurement", "8"]) == 2
    assert "at least 9 collocation points" in capsys.readouterr().err           # M = 3, N = 1: 9 modes
    assert main(args + ["--mu", "-1"]) == 2
    assert "mu must be" in capsys.readouterr().err
    assert main(args + ["--measurement-markers", "1,99"]) == 2
    assert "[99] do not exist" in capsys.readouterr().err
    assert main(["run", str(tmp_path / "none.npz"), "--out", str(tmp_path / "r.npz")]) == 2
    assert "no such file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(args + ["--horizons", "0.1,x"])


def test_recording_without_calibration_file_or_truth(short_recording, tmp_path, validate_format, capsys):
    """Someone else's recording: no calibration.yaml (calibrate from the chessboards), no truth."""
    rec = _copy_without(short_recording, tmp_path / "foreign", "calibration.yaml", "truth.npz")
    out = tmp_path / "r.npz"
    assert main(["run", str(rec), "--out", str(out), "--tracks-out", str(tmp_path / "t.npz")]) == 0
    validate_format(out)
    validate_format(tmp_path / "t.npz")
    res = load_results(out)
    # against the original recording's truth. The computed calibration's world frame is rotated
    # slightly against the true one, so positions are compared in-plane (tolerant) and the
    # deflection (relative to the rim plane, independent of that rotation) strictly.
    from vision.accuracy import match_markers_to_truth
    from vision.recording import Recording

    truth = Recording(short_recording).truth
    ids = match_markers_to_truth(res.frame, res.marker_xy_mm, truth, tol_mm=5.0)
    ok = ids >= 0
    assert ok.mean() > 0.9
    err = np.abs(res.measured_mm[:, ok] - truth.deflection_mm[:, ids[ok]])
    assert np.nanmedian(err) < 0.3
    # membrane calibrate writes the calibration.yaml the recording lacks, and then refuses to overwrite it
    assert main(["calibrate", str(rec)]) == 0
    assert "baseline" in capsys.readouterr().out
    assert (rec / "calibration.yaml").is_file()
    assert main(["calibrate", str(rec)]) == 2
    assert "exists" in capsys.readouterr().err


def test_excitation_hint_and_auto_frequency(short_recording, tmp_path):
    import json as _json

    rec = _copy_without(short_recording, tmp_path / "hinted")
    meta = _json.loads((rec / "recording.json").read_text())
    meta["excitation_hz"] = 0.71
    (rec / "recording.json").write_text(_json.dumps(meta))
    out = tmp_path / "r.npz"
    assert main(["run", str(rec), "--out", str(out)]) == 0
    assert _json.loads(load_results(out).params_json)["omega"] == pytest.approx(2 * np.pi * 0.71)
    if HEART_PHANTOM.is_file():
        out2 = tmp_path / "hp.npz"
        assert main(["run", str(HEART_PHANTOM), "--out", str(out2), "--M", "1", "--N", "1",
                     "--measurement-markers", "1,2,3", "--omega-hz", "auto"]) == 0
        omega = _json.loads(load_results(out2).params_json)["omega"]
        assert 1.3 < omega / (2 * np.pi) < 1.7  # about 90 beats per minute at the assumed 25 Hz


def test_cheap_checks_before_work_and_warnings_after(tmp_path, capsys):
    _synthetic_tracks(tmp_path / "tracks.npz", F=300)
    base = ["run", str(tmp_path / "tracks.npz"), "--out", str(tmp_path / "r.npz")]
    assert main(base + ["--omega-hz", "40"]) == 2                # 72 fps: Nyquist 36 Hz
    assert "above the Nyquist frequency 36 Hz" in capsys.readouterr().err
    assert main(base + ["--gate", "1e-9"]) == 2
    assert "gate_probability must be in [0.5, 1)" in capsys.readouterr().err


def test_timestamps_in_milliseconds_are_named(short_recording, tmp_path):
    import json
    import shutil

    from formats.recording import RecordingError
    from vision.recording import Recording

    rec = tmp_path / "rec"
    shutil.copytree(short_recording, rec)
    meta = json.loads((rec / "recording.json").read_text())
    n, fps = meta["frame_count"], meta["fps"]
    (rec / "t.csv").write_text("\n".join(f"{1000 * k / fps:.6f}" for k in range(n)) + "\n")
    meta["timestamps"] = "t.csv"
    (rec / "recording.json").write_text(json.dumps(meta))
    with pytest.raises(RecordingError, match="milliseconds"):
        Recording(rec)


def test_damaged_inputs_get_clear_errors(short_recording, tmp_path, capsys):
    import shutil

    rec = tmp_path / "V"
    shutil.copytree(short_recording, rec)
    meta = json.loads((rec / "recording.json").read_text())
    (rec / "recording.json").write_text(json.dumps({**meta, "frame_count": 10 ** 12}))
    assert main(["track", str(rec), "--out", str(tmp_path / "t.npz")]) == 2
    assert "frame_count" in capsys.readouterr().err
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    _synthetic_tracks(tmp_path / "T.npz", F=60)
    assert main(["run", str(tmp_path / "T.npz"), "--out", str(tmp_path / "r.npz"), "--params", str(deep)]) == 2
    assert "nested too deeply" in capsys.readouterr().err
    (tmp_path / "truth.npz").write_text("not an archive\n")
    assert main(["evaluate", str(tmp_path / "T.npz"), "--report", str(tmp_path / "rep"), "--truth",
                 str(tmp_path / "truth.npz")]) == 2
    err = capsys.readouterr().err
    assert "not an .npz file" in err and "pickled" not in err
    from ..._cli_data import write_synthetic_tracks

    write_synthetic_tracks(tmp_path / "short.npz", F=3, missing=0.0)
    assert main(["evaluate", str(tmp_path / "short.npz"), "--report", str(tmp_path / "rep2"), "--M", "1", "--N",
                 "0", "--n-measurement", "20", "--skip", "0"]) == 2
    assert "at least 10" in capsys.readouterr().err


def test_a_respiratory_series_with_an_acquisition_runs(tmp_path, capsys):
    _synthetic_tracks(tmp_path / "T.npz", F=120)
    assert main(["run", str(tmp_path / "T.npz"), "--out", str(tmp_path / "r.npz"), "--n-tr", "2", "--acquire-s", "1",
                 "--M", "1", "--N", "0", "--smooth", "off"]) == 0
    assert main(["run", str(tmp_path / "T.npz"), "--out", str(tmp_path / "r.npz"), "--n-tr", "2", "--acquire-s",
                 "off"]) == 2
    assert "--omega-resp-hz" in capsys.readouterr().err
