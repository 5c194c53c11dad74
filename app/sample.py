"""The sample recording the app opens by default: generated on first use, not stored in git.

A 10 s ``paper`` recording is about 75 MB of PNGs (the image noise does not compress), over
the 20 MB the repository may hold, so ``membrane app`` generates it into
``recordings/sample`` (next to the source tree; ``$MEMBRANE_RECORDINGS`` overrides the folder)
the first time, with a progress bar, in about 25 s on two cores.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from simulator import simulate_recording

__all__ = ["recordings_dir", "ensure_sample_recording", "SAMPLE_SECONDS", "SAMPLE_SEED"]

SAMPLE_SECONDS = 10.0
SAMPLE_SEED = 0


def recordings_dir() -> Path:
    env = os.environ.get("MEMBRANE_RECORDINGS")
    if env:
        return Path(env)
    repo = Path(__file__).resolve().parents[1]
    if (repo / "pyproject.toml").is_file():
        return repo / "recordings"
    return Path.home() / ".cache" / "membrane-motion" / "recordings"


def ensure_sample_recording(path: Path | None = None, *, seconds: float = SAMPLE_SECONDS) -> Path:
    """The sample recording's directory, generated first if it is not there.

    It is generated into ``<path>.partial`` beside it and renamed when whole, so an interrupted
    generation (Ctrl-C, a killed process) leaves no half-made sample: the next call removes the
    ``.partial`` folder, which only this function writes, and starts again. A non-empty ``path``
    without a recording is not ours to delete: a ValueError says so."""
    path = Path(path) if path is not None else recordings_dir() / "sample"
    if (path / "recording.json").is_file():
        return path
    if path.exists() and any(path.iterdir()):
        raise ValueError(f"{path}: exists but holds no recording.json (an interrupted generation?); remove it")
    partial = path.with_name(path.name + ".partial")
    if partial.exists():
        print(f"removing {partial}, left by an interrupted generation")
        shutil.rmtree(partial)
    print(f"generating the sample recording into {path} (paper preset, {seconds:g} s; once)")
    simulate_recording(partial, preset_name="paper", seconds=seconds, seed=SAMPLE_SEED)
    if path.exists():
        path.rmdir()                              # empty (checked above)
    os.replace(partial, path)
    return path
