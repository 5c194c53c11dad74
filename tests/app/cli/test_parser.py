"""The ``membrane`` command (app/cli/__init__.py, parser.py): every command and its help, and SIGTERM
during a write."""

import pytest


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


def test_every_command_is_there_and_explains_itself(capsys):
    from app.cli import build_parser

    parser = build_parser()
    commands = ("run", "simulate", "calibrate", "track", "evaluate", "fit", "sweep", "export", "app")
    with pytest.raises(SystemExit) as e:
        parser.parse_args(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert all(c in text for c in commands)
    for c in commands:
        with pytest.raises(SystemExit) as e:
            parser.parse_args([c, "--help"])
        assert e.value.code == 0 and "usage: membrane " + c in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        parser.parse_args(["nonsense"])
    assert e.value.code == 2 and "invalid choice" in capsys.readouterr().err
