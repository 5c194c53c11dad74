"""Shared test helpers: where shared/ is, and the format validator that checks what commands write."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

SHARED = Path(os.environ.get("MEMBRANE_SHARED", Path(__file__).resolve().parents[2] / "shared"))
VALIDATOR = SHARED / "checks" / "validate_format.py"
HEART_PHANTOM = SHARED / "data" / "heart-phantom" / "tracks.npz"


@pytest.fixture
def validate_format():
    """Run shared/checks/validate_format.py on paths; fails the test on any problem."""
    if not VALIDATOR.is_file():
        pytest.fail(f"the format validator is missing: {VALIDATOR} (set MEMBRANE_SHARED to the shared/ folder)")

    def check(*paths):
        proc = subprocess.run([sys.executable, str(VALIDATOR), *map(str, paths)], capture_output=True, text=True)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        return proc.stdout

    return check


@pytest.fixture(scope="session")
def short_recording(tmp_path_factory):
    """A 1.5 s `paper` recording with truth, made once per test session (about 12 s)."""
    from simulator import simulate_recording

    out = tmp_path_factory.mktemp("sim") / "rec"
    simulate_recording(out, preset_name="paper", seconds=1.5, seed=3, workers=2, progress=False)
    return out
