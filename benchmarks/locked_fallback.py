"""Wild predictions while not locked (issue 22): perfect tracks, no frequency given.

    python benchmarks/locked_fallback.py [--cases paper:14:0,paper:20:1,drift:20:0,drift:20:2]

The simulator's FEM membrane at the marker centres (the truth), half the markers hidden at
random, run with the defaults but no frequency (the cardiac fundamental is found in the first
6 s, starting from 0.9 Hz). Scored 0.5 s and 0.1 s ahead at held-out markers after 3 s: the filter's own
predictions ("before": the fallback of estimator.horizon.safe_ahead switched off) and the
results' ahead_mm ("after").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import estimator.run as run_module  # noqa: E402
from app.pipeline import run_tracks  # noqa: E402
from estimator import PRESETS, ModelParams  # noqa: E402
from formats import Tracks  # noqa: E402
from simulator.simulate import build_scene, run_physics  # noqa: E402


def case(preset: str, seconds: float, seed: int) -> str:
    scene = build_scene(preset, seed)
    p = scene.preset
    t = np.arange(int(seconds * p.fps)) / p.fps
    fields, _ = run_physics(scene, t, progress=False)
    defl = fields @ scene.mesh.interpolation(scene.marker_xy).T.toarray()
    pos = scene.frame.to_world(np.broadcast_to(scene.marker_xy, defl.shape + (2,)), defl)
    pos[np.random.default_rng(seed).uniform(size=defl.shape) < 0.5] = np.nan
    tracks = Tracks(t, pos, scene.frame)
    model = ModelParams(**PRESETS["default"]).replace(frequency="track", acquire_s=6.0, frame_states=True,
                                                     omega=2 * np.pi * 0.9)

    def go():
        return run_tracks(tracks, model, n_measurement=30, seed=0, horizons_s=(0.1, 0.5), smooth=False).results

    after = go()
    keep = run_module.safe_ahead
    run_module.safe_ahead = lambda t, ahead, *a, **k: ahead
    try:
        before = go()
    finally:
        run_module.safe_ahead = keep
    held, rows = ~after.is_measurement, t >= 3.0

    def err(res, h):
        e = np.abs(res.ahead_mm[h][rows][:, held] - defl[rows][:, held])
        return f"{np.nanmax(e):.2f} / {np.nanmean(e):.3f}"

    unlocked = t[~after.locked]
    return (f"| {preset}, {seconds:g} s, seed {seed} | {err(before, 1)} | {err(after, 1)} | {err(before, 0)} | "
            f"{err(after, 0)} | "
            f"{'0-' + format(unlocked.max(), '.1f') + ' s' if unlocked.size else 'never'} | {np.abs(defl).max():.1f} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="paper:14:0,paper:20:1,drift:20:0,drift:20:2")
    args = ap.parse_args(argv)
    print("| recording | 0.5 s before: max / mean (mm) | 0.5 s after | 0.1 s before | 0.1 s after | not locked | "
          "largest deflection (mm) |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for c in args.cases.split(","):
        preset, seconds, seed = c.split(":")
        print(case(preset, float(seconds), int(seed)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
