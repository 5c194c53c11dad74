"""The issue-43 cases of a careless or hostile user, one test each: the project accepts its own
output, a damaged calibration is named, sweep specs are checked whole, waits are bounded, an
interrupted order selection keeps its promise, and every message names the file, the key and the
cause in the user's units."""

import json
import math
import os
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from formats import load_results, load_tracks, save_tracks, strict_json

from ..._cli_data import write_synthetic_tracks
from ...vision.test_recording import make_recording

REPO = Path(__file__).resolve().parents[3]


def _never_seen(tmp_path, never=(5,), F=160, n=14):
    """A tracks file as `track` writes one when some markers were never measured (the spec allows it)."""
    write_synthetic_tracks(tmp_path / "full.npz", F=F, n=n)
    tr = load_tracks(tmp_path / "full.npz")
    pos = tr.position_mm.copy()
    pos[:, list(never)] = np.nan
    from formats import Tracks

    save_tracks(tmp_path / "t.npz", Tracks(tr.t, pos, tr.frame, dict(tr.extra)))
    return tmp_path / "t.npz", tr


def test_the_projects_own_tracks_with_a_marker_never_seen_are_accepted(tmp_path, capsys, validate_format):
    """track wrote a file with marker 5 never measured: run, evaluate and fit accept it, each says
    it left marker 5 out, and the results keep each marker's index in the file (marker_index)."""
    path, full = _never_seen(tmp_path)
    validate_format(path)
    out = tmp_path / "r.npz"
    assert main(["run", str(path), "--out", str(out), "--M", "1", "--N", "0"]) == 0
    said = capsys.readouterr().out
    assert "markers [5] have no finite position in any frame: left out" in said
    r = load_results(out)
    validate_format(out)
    kept = np.array([k for k in range(14) if k != 5])
    np.testing.assert_array_equal(r.extra["marker_index"], kept)
    np.testing.assert_allclose(r.marker_xy_mm.shape[0], 13)
    assert main(["evaluate", str(path), "--report", str(tmp_path / "rep"), "--M", "1", "--N", "0", "--skip", "0.5"]) == 0
    assert main(["fit", str(path), "--params-out", str(tmp_path / "p.json"), "--M", "1", "--N", "0",
                 "--max-evaluations", "20"]) == 0
    assert "markers [5]" in capsys.readouterr().out
    assert json.loads((tmp_path / "p.json").read_text())


def test_the_app_opens_the_projects_own_tracks_with_a_marker_never_seen(tmp_path):
    from app.session import Session

    path, _ = _never_seen(tmp_path)
    notes = []
    s = Session(path, log=notes.append)
    assert s.n_markers == 13 and any("markers [5]" in n for n in notes)


def test_too_few_markers_left_say_so(tmp_path, capsys):
    path, _ = _never_seen(tmp_path, never=tuple(range(1, 14)))
    assert main(["run", str(path), "--out", str(tmp_path / "r.npz")]) == 2
    err = capsys.readouterr().err
    assert "1 of 14 markers have a finite position in any frame; a run needs at least two" in err


CALIBRATIONS = [
    ("K1", "!!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 80., 0., 31.5, 0., 80., 23.5, 0., 0. ]",
     "'K1' declares 3 x 3 but its data has 8 values"),
    ("K1", '"hello"', "K1"),
    ("T", "!!opencv-matrix\n   rows: 3\n   cols: 1\n   dt: d\n   data: [ 0., 0., 0. ]", "baseline"),
    ("K1", "!!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 1e-300, 0., 31.5, 0., 1e-300, 23.5, 0., 0., 1. ]",
     "focal length"),
    ("K1", "!!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 1e300, 0., 31.5, 0., 1e300, 23.5, 0., 0., 1. ]",
     "focal length"),
]


@pytest.mark.parametrize("key, value, match", CALIBRATIONS)
def test_a_damaged_calibration_is_named_with_its_cause(tmp_path, capsys, key, value, match):
    """A 3x3 matrix of 8 values, a string for K1 (cv2.error tracebacks), T = 0 ("Singular matrix"),
    fx = 1e-300 or 1e300 (a bounds error, or 'no markers were found'): track names the file, the
    matrix and the cause, exit 2."""
    rec = make_recording(tmp_path / "r", n=3)
    text = (rec / "calibration.yaml").read_text()
    lines, out, skip = text.splitlines(), [], False
    for line in lines:
        if line.startswith(f"{key}:"):
            out.append(f"{key}: {value}")
            skip = True
            continue
        if skip and line.startswith("   "):
            continue
        skip = False
        out.append(line)
    (rec / "calibration.yaml").write_text("\n".join(out) + "\n")
    assert main(["track", str(rec), "--out", str(tmp_path / "t.npz")]) == 2
    err = capsys.readouterr().err
    assert "calibration.yaml" in err and match in err and "Traceback" not in err, err


@pytest.mark.parametrize("spec, match", [
    ('inputs = ["*.npz"]\n[grid]\nM = [1]\n[fit]\nfree = "mu"\n', "[fit] free must be a list of parameter names"),
    ('inputs = ["*.npz"]\n[grid]\nomega = ["abc"]\n', "omega"),
    ('inputs = ["*.npz"]\n[random]\nn = 2\nsigma_w = {uniform = [0.1, inf]}\n', "two finite numbers"),
    ('inputs = ["*.npz"]\n[grid]\nomega_hz = [1e6]\n', "omega_hz"),
])
def test_sweep_specs_are_checked_whole_before_any_task(tmp_path, capsys, spec, match):
    write_synthetic_tracks(tmp_path / "a.npz", F=50, n=20)
    (tmp_path / "spec.toml").write_text(spec)
    assert main(["sweep", str(tmp_path / "spec.toml"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "spec.toml" in err and match in err and "Traceback" not in err, err
    assert not (tmp_path / "out").exists()


def test_a_scheduler_that_accepts_and_never_answers_is_named_in_bounded_time():
    """A listener that accepts the connection and says nothing: named as no Dask scheduler within
    the timeout (it was waited for until killed)."""
    from app.sweep.runner import connect_scheduler

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    held = []
    stop = threading.Event()

    def accept():
        srv.settimeout(0.2)
        while not stop.is_set():
            try:
                held.append(srv.accept()[0])
            except OSError:
                pass

    th = threading.Thread(target=accept, daemon=True)
    th.start()
    try:
        t0 = time.monotonic()
        with pytest.raises(ValueError, match="no Dask scheduler answered within 2 s"):
            connect_scheduler(f"tcp://127.0.0.1:{srv.getsockname()[1]}", timeout_s=2.0)
        assert time.monotonic() - t0 < 30
    finally:
        stop.set()
        th.join()
        for c in held:
            c.close()
        srv.close()


@pytest.mark.slow
def test_ctrl_c_during_the_parallel_order_selection_writes_the_best_so_far(tmp_path):
    """Ctrl-C in `fit --select-order` (its tries in worker processes): exit 130, no traceback, and
    the best order so far written as strict JSON (it ended in chained tracebacks, nothing written)."""
    write_synthetic_tracks(tmp_path / "t.npz", F=600, n=30)
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())", "fit",
                             "t.npz", "--select-order", "--params-out", "p.json"], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []

    def read():
        for line in proc.stdout:
            lines.append(line)

    th = threading.Thread(target=read, daemon=True)
    th.start()
    t0 = time.time()
    while time.time() - t0 < 120 and not any("order" in x and ("BIC" in x or "tried" in x) for x in lines):
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    assert proc.poll() is None, "".join(lines)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=120)
    th.join(timeout=10)
    text = "".join(lines)
    assert proc.returncode == 130, text
    assert "Traceback" not in text and "release unlocked lock" not in text, text
    data = json.loads((tmp_path / "p.json").read_text(), parse_constant=lambda c: pytest.fail(f"bare {c} in JSON"))
    assert isinstance(data, dict) and data


def test_strict_json_writes_null_for_what_json_cannot_hold():
    text = strict_json({"a": float("nan"), "b": [1.0, float("inf"), -float("inf")], "c": np.float64(2.5),
                        "d": np.array([np.nan, 1.0]), "e": np.int64(3), "f": np.bool_(True)})
    assert json.loads(text, parse_constant=lambda c: pytest.fail(c)) == {
        "a": None, "b": [1.0, None, None], "c": 2.5, "d": [None, 1.0], "e": 3, "f": True}


def test_calibration_yaml_gets_the_modes_of_every_other_output(tmp_path):
    """cv2.FileStorage made calibration.yaml 0600, every other output 0644 (umask 022)."""
    from formats.calibration import save_calibration

    from ...vision.test_recording import _calibration

    umask = os.umask(0o022)
    try:
        save_calibration(tmp_path / "calibration.yaml", _calibration())
        assert stat.S_IMODE((tmp_path / "calibration.yaml").stat().st_mode) == 0o644
    finally:
        os.umask(umask)


def test_a_huge_frame_count_costs_the_frames_present(tmp_path, monkeypatch):
    """frame_count 10^7 with 3 frames present: the missing frame is named after looking at the
    frames there, not at 10^7 names (it took 116 s)."""
    from formats import RecordingError
    from vision.recording import Recording

    rec = make_recording(tmp_path / "r", n=3)
    meta = json.loads((rec / "recording.json").read_text())
    meta["frame_count"] = 10_000_000
    (rec / "recording.json").write_text(json.dumps(meta))
    looked = []
    real = Path.is_file
    monkeypatch.setattr(Path, "is_file", lambda self: looked.append(self) or real(self))
    with pytest.raises(RecordingError, match="left frame file left/000003.png missing .frame_count is 10000000; 3 "):
        Recording(rec)
    assert len(looked) < 50


def test_messages_name_the_file_the_key_and_the_cause(tmp_path, capsys):
    """The issue's anonymous or misleading messages, each now naming what is wrong."""
    rec = make_recording(tmp_path / "r", n=3)
    # calibrate with calibration.yaml present but no calibration/: not "neither ... present"
    assert main(["calibrate", str(rec)]) == 2
    err = capsys.readouterr().err
    assert "no calibration/ folder of chessboard pairs" in err and "calibration.yaml is there" in err
    # excitation_hz of 1 MHz: said in Hz, with the key
    meta = json.loads((rec / "recording.json").read_text())
    (rec / "recording.json").write_text(json.dumps({**meta, "excitation_hz": 1e6}))
    assert main(["track", str(rec), "--out", str(tmp_path / "t.npz")]) == 2
    err = capsys.readouterr().err
    assert "'excitation_hz' = 1e+06 Hz is at or above half the frame rate (36 Hz)" in err and "rad" not in err
    (rec / "recording.json").write_text(json.dumps(meta))
    # a 5000-digit integer in a parameters file: the file named
    write_synthetic_tracks(tmp_path / "a.npz", F=60)
    (tmp_path / "p.json").write_text('{"M": ' + "9" * 5000 + "}")
    assert main(["run", str(tmp_path / "a.npz"), "--out", str(tmp_path / "o.npz"), "--params",
                 str(tmp_path / "p.json")]) == 2
    err = capsys.readouterr().err
    assert "p.json: not valid JSON" in err and "Traceback" not in err
    # a results file where tracks are read, and a results file lacking prior_mm
    assert main(["run", str(tmp_path / "a.npz"), "--out", str(tmp_path / "o.npz"), "--M", "1", "--N", "0"]) == 0
    capsys.readouterr()
    assert main(["fit", str(tmp_path / "o.npz"), "--params-out", str(tmp_path / "f.json")]) == 2
    assert "o.npz: a results file (it has 'prior_mm'), not a tracks file" in capsys.readouterr().err
    data = dict(np.load(tmp_path / "o.npz", allow_pickle=False))
    data.pop("prior_mm")
    np.savez(tmp_path / "np.npz", **data)
    assert main(["evaluate", str(tmp_path / "np.npz"), "--report", str(tmp_path / "rep")]) == 2
    assert "np.npz: looks like a results file but lacks its required array 'prior_mm'" in capsys.readouterr().err
    # --save-dir that is a file
    assert main(["app", str(tmp_path / "a.npz"), "--save-dir", str(rec / "recording.json"), "--port", "1"]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err


def test_a_point_models_message_says_point_model_once(tmp_path):
    from app.pipeline.plan import read_point_params

    from ...estimator.points.test_model import _model

    d = _model().to_dict()
    d["f_cardiac_hz"] = 0.0
    (tmp_path / "hp.json").write_text(strict_json(d))
    with pytest.raises(ValueError) as e:
        read_point_params(tmp_path / "hp.json")
    assert str(e.value).count("point model") == 1 and "f_cardiac_hz must be > 0" in str(e.value)
    assert str(tmp_path / "hp.json") in str(e.value)


def test_a_gap_of_a_billion_seconds_leaks_no_numpy_warning(tmp_path, capsys):
    """Timestamps with a 1e9 s gap: the run's result, or a clear error, and no RuntimeWarning
    from numpy with its source line."""
    write_synthetic_tracks(tmp_path / "a.npz", F=120)
    tr = load_tracks(tmp_path / "a.npz")
    t = tr.t.copy()
    t[60:] += 1e9
    from formats import Tracks

    save_tracks(tmp_path / "g.npz", Tracks(t, tr.position_mm, tr.frame, dict(tr.extra)))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        rc = main(["run", str(tmp_path / "g.npz"), "--out", str(tmp_path / "o.npz"), "--M", "1", "--N", "0"])
    err = capsys.readouterr().err
    assert rc in (0, 2) and "RuntimeWarning" not in err and "Traceback" not in err, err
    if rc == 0:
        r = load_results(tmp_path / "o.npz")
        assert np.isfinite(r.prior_mm[:60]).any() and math.isfinite(float(r.t[-1]))
