"""``membrane run`` end to end on tracks files."""

import json

import numpy as np
import pytest

from app.cli import main
from formats import load_results

from .._cli_data import write_synthetic_tracks as _synthetic_tracks
from ..conftest import HEART_PHANTOM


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
    assert main(args + ["--n-measurement", "12"]) == 2
    assert "at least 15 collocation points" in capsys.readouterr().err          # M = 3, N = 2: 15 modes
    assert main(args + ["--mu", "-1"]) == 2
    assert "mu must be" in capsys.readouterr().err
    assert main(args + ["--measurement-markers", "1,99"]) == 2
    assert "[99] do not exist" in capsys.readouterr().err
    assert main(["run", str(tmp_path / "none.npz"), "--out", str(tmp_path / "r.npz")]) == 2
    assert "no such file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(args + ["--horizons", "0.1,x"])


def _copy_without(src, dst, *names):
    import shutil

    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(*names))
    return dst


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


def test_app_session_without_truth(short_recording, tmp_path):
    from app.session import Selection, Session

    rec = _copy_without(short_recording, tmp_path / "notruth", "truth.npz")
    s = Session(rec, selection=Selection(n_measurement=24), log=lambda *a: None)
    assert s.truth_deflection is None and s.current.metrics.reference == "measured"
    v = s.frame_view(10)
    assert v.truth is None and np.isfinite(v.mesh_mean).all()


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


def test_outputs_are_checked_before_any_work_and_never_replace_an_input(tmp_path, capsys):
    import hashlib

    _synthetic_tracks(tmp_path / "tracks.npz", F=60)
    digest = hashlib.sha256((tmp_path / "tracks.npz").read_bytes()).hexdigest()
    (tmp_path / "adir").mkdir()
    cases = [
        (["run", "tracks.npz", "--out", "tracks.npz"], "would overwrite the input"),
        (["run", "tracks.npz", "--out", "missing/r.npz"], "the folder missing does not exist"),
        (["run", "tracks.npz", "--out", "adir"], "is a directory"),
        (["run", "tracks.npz", "--out", "r.npz", "--tracks-out", "t.npz"], "--tracks-out is for recordings"),
        (["evaluate", "tracks.npz", "--report", "tracks.npz"], "is not a directory"),
        (["evaluate", "tracks.npz", "--report", "rep", "--point", "-1"], "start at 0"),
        (["evaluate", "tracks.npz", "--report", "rep", "--point", "999"], "--point 999"),
        (["fit", "tracks.npz", "--params-out", "tracks.npz"], "would overwrite the input"),
    ]
    import os

    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        for argv, match in cases:
            assert main(argv) == 2, argv
            err = capsys.readouterr().err
            assert match in err, (argv, err)
    finally:
        os.chdir(cwd)
    assert hashlib.sha256((tmp_path / "tracks.npz").read_bytes()).hexdigest() == digest
    assert not (tmp_path / "rep").exists() and not (tmp_path / "r.npz").exists()


@pytest.mark.parametrize("argv, match", [
    (["app", "--port", "70000"], "a port is 1..65535"),
    (["app", "--port", "-1"], "a port is 1..65535"),
    (["app", "--port", "http"], "expected a port number"),
])
def test_app_refuses_a_bad_port_at_once(argv, match, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and match in capsys.readouterr().err


def test_app_refuses_a_bad_host_or_a_busy_port_before_tracking(capsys):
    import socket

    assert main(["app", "--host", "999.1.1.1"]) == 2
    assert "not an address of this machine" in capsys.readouterr().err
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert main(["app", "--port", str(port)]) == 2
        assert "another program serves on that port" in capsys.readouterr().err
    # an address that is not this machine's: said so, not blamed on a port
    assert main(["app", "--host", "8.8.8.8"]) == 2
    err = capsys.readouterr().err
    assert "not an address of this machine" in err and "port" not in err.split(":")[-1]


def test_written_files_get_ordinary_permissions(tmp_path):
    import os
    import stat

    from formats import write_text_atomic

    umask = os.umask(0o022)
    try:
        p = write_text_atomic(tmp_path / "a.txt", "x")
        assert stat.S_IMODE(p.stat().st_mode) == 0o644
        os.chmod(p, 0o600)
        write_text_atomic(p, "y")                    # a replaced file keeps its permissions
        assert stat.S_IMODE(p.stat().st_mode) == 0o600 and p.read_text() == "y"
    finally:
        os.umask(umask)


def test_calibrate_force_repairs_a_broken_calibration_file(short_recording, tmp_path, capsys):
    import shutil

    rec = tmp_path / "rec"
    shutil.copytree(short_recording, rec)
    (rec / "calibration.yaml").write_text("garbage: [\n")
    assert main(["run", str(rec), "--out", str(tmp_path / "r.npz")]) == 2
    assert "cannot be parsed" in capsys.readouterr().err
    assert main(["calibrate", str(rec)]) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["calibrate", str(rec), "--force"]) == 0
    assert main(["run", str(rec), "--out", str(tmp_path / "r.npz")]) == 0


def test_cheap_checks_before_work_and_warnings_after(tmp_path, capsys):
    _synthetic_tracks(tmp_path / "tracks.npz", F=300)
    base = ["run", str(tmp_path / "tracks.npz"), "--out", str(tmp_path / "r.npz")]
    assert main(base + ["--omega-hz", "40"]) == 2                # 72 fps: Nyquist 36 Hz
    assert "above the Nyquist frequency 36 Hz" in capsys.readouterr().err
    assert main(base + ["--gate", "1e-9"]) == 2
    assert "gate_probability must be in [0.5, 1)" in capsys.readouterr().err


def test_run_warnings_name_what_went_wrong():
    from types import SimpleNamespace

    from app.pipeline import run_warnings

    F, M = 40, 3
    measured = np.tile(np.linspace(-1, 1, F)[:, None], (1, M))
    ok = SimpleNamespace(is_measurement=np.array([True, True, False]), measured_mm=measured,
                         used=np.ones((F, M), bool), posterior_mm=measured.copy(), nis=np.full(F, 2.0))
    assert run_warnings(ok) == []
    gated = SimpleNamespace(**{**vars(ok), "used": np.zeros((F, M), bool)})
    assert "0 of 80 offered measurements" in run_warnings(gated)[0]
    runaway = SimpleNamespace(**{**vars(ok), "posterior_mm": 1e6 * measured})
    assert any("diverged" in w for w in run_warnings(runaway))
    inconsistent = SimpleNamespace(**{**vars(ok), "nis": np.full(F, 2 * 400.0)})
    assert any("20 times larger" in w for w in run_warnings(inconsistent))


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


def test_export_writes_a_scene_file_and_an_offline_page_and_refuses_bad_input(short_recording, tmp_path, capsys):
    import base64
    import re

    for argv, match in (
        (["--out", str(short_recording / "exports")], "lies inside the input"),
        (["--out", str(tmp_path / "e"), "--every", "0"], "--every must be >= 1"),
        (["--out", str(tmp_path / "e"), "--exaggerate", "0.5"], "--exaggerate must be in"),
        (["--out", str(tmp_path / "e"), "--color-by", "curvature"], "--color-by must be one of"),
    ):
        assert main(["export", str(short_recording), *argv]) == 2
        assert match in capsys.readouterr().err
    assert not (short_recording / "exports").exists()
    out = tmp_path / "export"
    assert main(["export", str(short_recording), "--out", str(out), "--every", "10"]) == 0
    data = (out / "membrane.viser").read_bytes()
    html = (out / "index.html").read_text()
    # the page embeds exactly the scene file, for viser's client to play from disk
    embedded = re.search(r'__VISER_EMBED_DATA__="([A-Za-z0-9+/=]+)"', html).group(1)
    assert base64.b64decode(embedded) == data and len(data) > 10_000
    assert "frames" in capsys.readouterr().out


def _digests(folder):
    import hashlib

    return {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_no_command_replaces_or_writes_into_an_input(short_recording, tmp_path, capsys):
    """Issue 25's cases: each refused before any work, naming the option, every input byte-identical."""
    import os
    import shutil

    rec = tmp_path / "V"
    shutil.copytree(short_recording, rec)
    _synthetic_tracks(tmp_path / "T.npz", F=60)
    params = tmp_path / "P.json"
    params.write_text(json.dumps({"M": 1, "N": 0}))
    os.mkfifo(tmp_path / "fifo")
    os.symlink(tmp_path / "fifo", tmp_path / "link")
    before = _digests(tmp_path)
    cases = [
        (["calibrate", str(rec), "--out", str(rec / "recording.json"), "--force"], "lies inside the input"),
        (["calibrate", str(rec), "--out", str(rec / "left" / "000000.png"), "--force"], "lies inside the input"),
        (["calibrate", str(rec), "--out", str(rec / "truth.npz"), "--force"], "lies inside the input"),
        (["fit", str(tmp_path / "T.npz"), "--params", str(params), "--params-out", str(params)],
         "would overwrite the input"),
        (["run", str(tmp_path / "T.npz"), "--out", str(tmp_path / "fifo")], "not a regular file"),
        (["run", str(tmp_path / "T.npz"), "--out", str(tmp_path / "link")], "not a regular file"),
        (["evaluate", str(rec), "--report", str(rec / "report")], "lies inside the input"),
        (["run", str(tmp_path / "T.npz"), "--out", str(tmp_path / "r.npz"), "--sigma-w", "1e300"], "sigma_w"),
        (["run", str(tmp_path / "T.npz"), "--out", str(tmp_path / "r.npz"), "--sigma-v", "1e300"], "sigma_v_mm"),
        (["run", str(tmp_path / "T.npz"), "--out", str(tmp_path / "r.npz"), "--sigma-theta", "1e300"], "sigma_theta"),
        (["run", str(tmp_path / "T.npz"), "--out", str(tmp_path / "r.npz"), "--sigma-omega", "1e300"], "sigma_omega"),
        (["run", str(tmp_path / "T.npz"), "--out", str(tmp_path / "r.npz"), "--n-tp", "100000"], "n_tp = 100000"),
        (["run", str(tmp_path / "T.npz"), "--out", str(tmp_path / "r.npz"), "--preset", "paper", "--params",
          str(params)], "both give the whole model"),
        (["run", str(tmp_path / "T.npz"), "--out", str(tmp_path / "r.npz"), "--gate", "1"], "accept every"),
    ]
    for argv, match in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert match in err, (argv, err)
        assert "Traceback" not in err
    assert _digests(tmp_path) == before
    assert not (tmp_path / "r.npz").exists() and not (rec / "report").exists()
    with pytest.raises(SystemExit):
        main(["run", str(tmp_path / "T.npz"), "--out", str(tmp_path / "r.npz"), "--seed", "-1"])
    assert "--seed" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["fit", str(tmp_path / "T.npz"), "--params-out", str(tmp_path / "f.json"), "--max-evaluations", "0"])
    assert "--max-evaluations" in capsys.readouterr().err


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
    from .._cli_data import write_synthetic_tracks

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


def test_sigterm_during_a_write_removes_the_partial_file(tmp_path):
    """SIGTERM while a command writes: the temporary file goes, the previous file stays, exit 143."""
    import signal
    import subprocess
    import sys
    import time

    target = tmp_path / "out.bin"
    target.write_bytes(b"previous")
    code = f"""
import sys, time
from app import cli
from app.cli import parser
def slow(args):
    from formats.npz import _atomic
    _atomic({str(target)!r}, lambda f: (f.write(b"x" * 1_000_000), f.flush(), time.sleep(60)))
    return 0
parser.cmd_simulate = slow   # build_parser reads the name when main builds it
sys.exit(cli.main(["simulate", "--out", {str(tmp_path / "rec")!r}, "--seconds", "1"]))
"""
    proc = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not list(tmp_path.glob(".out.bin.*.partial")):
        assert time.time() - t0 < 30 and proc.poll() is None, "the write never started"
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 143, err
    assert "terminated" in err and "Traceback" not in err
    assert not list(tmp_path.glob("*.partial")) and not list(tmp_path.glob(".*.partial"))
    assert target.read_bytes() == b"previous"
