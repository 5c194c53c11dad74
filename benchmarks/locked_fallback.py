"""Wild predictions while not locked (issue 22): perfect tracks, no frequency given.

    python benchmarks/locked_fallback.py [--cases paper:14:0,paper:20:1,drift:20:0,drift:20:2] [--leads 0.1,0.2,0.3,0.5]

The simulator's FEM membrane at the marker centres (the truth), half the markers hidden at
random, run with the defaults but no frequency (the cardiac fundamental is found in the first
6 s, starting from 0.9 Hz). Scored at each lead at held-out markers after 3 s, max / mean (mm):
the filter's own predictions (the fallback of estimator.run.horizon.safe_ahead switched off) and
the results' ahead_mm.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import estimator.run.filter_run as run_module  # noqa: E402
from app.pipeline import run_tracks  # noqa: E402
from estimator import PRESETS, ModelParams  # noqa: E402
from formats import Tracks  # noqa: E402
from simulator.simulate import build_scene, run_physics  # noqa: E402


def case(preset: str, seconds: float, seed: int, leads) -> list[str]:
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
        return run_tracks(tracks, model, n_measurement=30, seed=0, horizons_s=tuple(leads), smooth=False).results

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
    name = (f"{preset}, {seconds:g} s, seed {seed} (not locked "
            f"{'0-' + format(unlocked.max(), '.1f') + ' s' if unlocked.size else 'never'}; largest deflection "
            f"{np.abs(defl).max():.1f} mm)")
    return [f"| {name} | {label} | " + " | ".join(err(res, h) for h in range(len(leads))) + " |"
            for label, res in (("filter only", before), ("results", after))]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="paper:14:0,paper:20:1,drift:20:0,drift:20:2")
    ap.add_argument("--leads", default="0.1,0.2,0.3,0.5")
    args = ap.parse_args(argv)
    leads = [float(x) for x in args.leads.split(",")]
    print("| recording | predictions | " + " | ".join(f"{h:g} s ahead: max / mean (mm)" for h in leads) + " |")
    print("| --- | --- | " + " | ".join("---:" for _ in leads) + " |")
    for c in args.cases.split(","):
        preset, seconds, seed = c.split(":")
        print("\n".join(case(preset, float(seconds), int(seed), leads)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
