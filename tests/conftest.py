"""Shared test helpers: where shared/ is, the data the project carries, and the format validator.

The real heart trajectories are carried in ``tests/data`` (with their licence and source), so
a fresh clone's tests need nothing outside it. Material only in ``../shared`` (the format
validator, the foreign development recording) is looked up there: a test of it skips, with
the reason, when it is absent, unless ``MEMBRANE_REQUIRE_SHARED=1`` (as in ``.ci/run``), when
it fails.
"""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SHARED = Path(os.environ.get("MEMBRANE_SHARED", Path(__file__).resolve().parents[2] / "shared"))
VALIDATOR = SHARED / "checks" / "validate_format.py"
FOREIGN_DEV = SHARED / "data" / "foreign-paper-4s"
FOREIGN_TEXTURE = SHARED / "data" / "foreign-texture-4s"
DATA = Path(__file__).resolve().parent / "data"
HEART_PHANTOM = DATA / "heart-phantom" / "tracks.npz"
HEART_INVIVO_TRAIN = DATA / "heart-invivo-train" / "tracks.npz"
REQUIRE_SHARED = os.environ.get("MEMBRANE_REQUIRE_SHARED", "") not in ("", "0")


def need_shared(path: Path, what: str) -> None:
    """Skip (or, with MEMBRANE_REQUIRE_SHARED=1, fail) a test whose material is only in ../shared."""
    if path.exists():
        return
    msg = (f"{what} is only in the shared/ folder, absent here ({path}); set MEMBRANE_SHARED to it, or "
           "MEMBRANE_REQUIRE_SHARED=1 to make its absence a failure")
    if REQUIRE_SHARED:
        pytest.fail(msg)
    pytest.skip(msg)


@pytest.fixture
def validate_format():
    """Run shared/checks/validate_format.py on paths; fails the test on any problem."""
    def check(*paths):
        # skips here, after the test's own assertions, when the validator is absent
        need_shared(VALIDATOR, "the format validator (shared/checks/validate_format.py)")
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


@pytest.fixture(scope="session")
def textured_recording(tmp_path_factory):
    """A 2 s markerless `texture-fine-grain` recording with truth at its points of interest (about 15 s)."""
    from simulator import simulate_recording

    out = tmp_path_factory.mktemp("sim") / "textured"
    simulate_recording(out, preset_name="texture-fine-grain", seconds=2.0, seed=5, workers=2, progress=False)
    return out


def synthetic_tracks(F=200, n=12, with_frame=True, seed=0):
    """Tracks of a membrane in its fundamental mode at 0.9 Hz in a tilted frame (closed form), 30 %
    missing: ``(tracks, frame, xy, u)``."""
    from estimator import ModalBasis
    from formats import MembraneFrame, Tracks

    rng = np.random.default_rng(seed)
    frame = MembraneFrame.from_plane([3.0, -2.0, 300.0], [0.1, -0.2, -1.0], 60.0)
    r = 60 * np.sqrt(rng.uniform(0.02, 0.8, n))
    phi = rng.uniform(-np.pi, np.pi, n)
    t = np.arange(F) / 72
    u = 5 * np.sin(2 * np.pi * 0.9 * t)[:, None] * ModalBasis(1, 0, 60.0).values(r, phi)[None, :, 0]
    xy = np.column_stack([r * np.cos(phi), r * np.sin(phi)])
    pos = frame.to_world(np.broadcast_to(xy, (F, n, 2)), u)
    pos[rng.uniform(size=(F, n)) < 0.3] = np.nan
    return Tracks(t, pos, frame if with_frame else None), frame, xy, u
