"""The one output policy of every command (app/cli/outputs.py): checked before any work, never an
input replaced or written into, ordinary permissions."""

import json

import pytest

from app.cli import main

from ..._cli_data import write_synthetic_tracks as _synthetic_tracks


def _digests(folder):
    import hashlib

    return {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}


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


def test_an_unwritable_folder_is_refused_before_any_work(short_recording, tmp_path, capsys):
    """Issue 25: a folder that cannot take a file is found before the work, for every command that
    writes one. /proc refuses new files even to root (CI runs as root, where a chmod'ed folder
    would still be writable)."""
    _synthetic_tracks(tmp_path / "T.npz", F=60)
    cases = [
        ["run", str(tmp_path / "T.npz"), "--out", "/proc/r.npz"],
        ["fit", str(tmp_path / "T.npz"), "--params-out", "/proc/p.json"],
        ["track", str(short_recording), "--out", "/proc/t.npz"],
        ["calibrate", str(short_recording), "--out", "/proc/cal.yaml"],
        ["evaluate", str(tmp_path / "T.npz"), "--report", "/proc/rep"],
    ]
    for argv in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert "the folder /proc is not writable" in err and "Traceback" not in err, (argv, err)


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


def test_a_missing_input_is_refused_before_the_heavy_modules_load(tmp_path, capsys):
    """Every command that reads an input names a missing one (and a missing --params or
    --truth) at once, before it loads the estimator, vision or the app: checked here in a fresh
    interpreter, where those modules must still be unloaded after the refusal."""
    import subprocess
    import sys

    missing = str(tmp_path / "none")
    cases = [["run", missing, "--out", str(tmp_path / "r.npz")],
             ["evaluate", missing, "--report", str(tmp_path / "rep")],
             ["fit", missing, "--params-out", str(tmp_path / "p.json")],
             ["track", missing, "--out", str(tmp_path / "t.npz")],
             ["export", missing, "--out", str(tmp_path / "x")],
             ["app", missing]]
    code = ("import sys; from app.cli import main; rc = main(sys.argv[1:]); "
            "heavy = [m for m in ('estimator.filter.estimator', 'vision.recording', 'app.pipeline.run', 'app.viewer') "
            "if m in sys.modules]; print('HEAVY', heavy); sys.exit(rc)")
    for argv in cases:
        p = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=60)
        assert p.returncode == 2, (argv, p.stderr)
        assert f"{missing}: no such file or folder" in p.stderr, (argv, p.stderr)
        assert "HEAVY []" in p.stdout, (argv, p.stdout)
