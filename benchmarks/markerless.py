"""Markerless tracking through the whole pipeline, scored at the points of interest against the truth.

    python benchmarks/markerless.py [--seconds 12] [--cache DIR] [--seed 0] [--shared DIR] [--json FILE]

Rows: the shared development recording (``../shared/data/foreign-texture-4s``, another renderer's,
scored after 1 s), the simulator's three textured looks (:data:`simulator.TEXTURED_LOOKS`, rendered
once into ``--cache``, scored after 3 s) and, for the markers' no-regression check, the ``paper``
preset (its held-out markers). Each recording runs as ``membrane run REC --horizons 0.1,0.5`` runs it
(the defaults; the surface from ``recording.json``). Columns:

- points measured per frame: texture points (of those followed) and points of interest (of those
  visible in both cameras, the truth says);
- wrong measurements: what the tracker measured at a point of interest more than 1 mm from the true
  surface (never fed to the filter there, but the same tracker measures the texture points);
- one frame ahead (deflection) mean / max, 0.1 s ahead mean, the 3-D position one frame ahead, the
  largest 0.5 s error after the warm-up, at the points of interest (at the held-out markers for the
  marker recording);
- the rim plane the results report: its height above the true one along the true normal through the
  true centre;
- tracking: ms of the tracker per stereo frame (the run's frame loop, decoding and the filter excluded).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from app.evaluation.stats import marker_truth
from app.pipeline import InputFacts, RunOptions, resolve_plan, run_recording
from formats import MembraneFrame
from simulator import TEXTURED_LOOKS, simulate_recording
from vision.recording import Recording

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "foreign-texture-4s"


def _plane_height(frame: MembraneFrame, true: MembraneFrame) -> float:
    """How far the plane of ``frame`` lies from the true rim plane, along the true normal through the
    true centre (mm)."""
    n = frame.normal if frame.normal @ true.normal > 0 else -frame.normal
    return float((frame.center_mm - true.center_mm) @ n / (true.normal @ n))


def score(rec: Recording, res, skip_s: float) -> dict:
    """The columns of the module docstring for one run's results."""
    truth = rec.truth
    poi = np.asarray(res.extra.get("is_point_of_interest", np.zeros(res.n_markers, bool)), bool)
    ids, pos, u_true = marker_truth(res.frame, res.marker_xy_mm, truth, points_of_interest=poi)
    scored = poi if poi.any() else (~res.is_measurement & (ids >= 0))
    k = res.t >= skip_s
    one = np.abs(res.prior_mm[k][:, scored] - u_true[k][:, scored])
    h = list(np.round(res.horizons_s, 6))
    a01 = np.abs(res.ahead_mm[h.index(0.1)][k][:, scored] - u_true[k][:, scored])
    a05 = np.abs(res.ahead_mm[h.index(0.5)][k][:, scored] - u_true[k][:, scored])
    p3 = np.linalg.norm(res.position_prior_mm[k][:, scored] - pos[k][:, scored], axis=-1)
    matched = ids >= 0
    meas = res.measured_mm[:, matched]
    wrong = int((np.abs(meas - u_true[:, matched]) > 1.0).sum())
    vis = (truth.visible_left & truth.visible_right)[:, ids[matched]]
    tf = MembraneFrame(truth.membrane_center_mm, truth.membrane_normal, truth.membrane_x_axis, truth.radius_mm)
    tracked = ~poi
    return dict(
        tracked_per_frame=float(np.isfinite(res.measured_mm[:, tracked]).sum(axis=1).mean()),
        tracked_points=int(tracked.sum()),
        poi_per_frame=float(np.isfinite(meas).sum(axis=1).mean()), poi_visible_per_frame=float(vis.sum(axis=1).mean()),
        measured_at_scored=int(np.isfinite(meas).sum()), wrong=wrong,
        hidden_measured=int((np.isfinite(meas) & ~vis).sum()),
        one_mean=float(np.nanmean(one)), one_max=float(np.nanmax(one)), ahead01_mean=float(np.nanmean(a01)),
        p3_mean=float(np.nanmean(p3)), ahead05_max=float(np.nanmax(a05)),
        rim_offset_mm=_plane_height(res.frame, tf),
        scored_points=int(scored.sum()))


def run(path: Path, skip_s: float) -> dict:
    rec = Recording(path)
    quiet = lambda *a: None  # noqa: E731
    plan = resolve_plan(RunOptions(horizons_s=(0.1, 0.5), smooth=False), InputFacts.of_recording(rec), log=quiet)
    from vision.texture import TextureTracker
    from vision.tracking import StereoTracker

    spent = []
    originals = {cls: cls.track for cls in (TextureTracker, StereoTracker)}

    def timed(orig):
        def track(self, *a, **kw):
            t0 = time.perf_counter()
            out = orig(self, *a, **kw)
            spent.append(time.perf_counter() - t0)
            return out
        return track

    for cls, orig in originals.items():          # the tracker's own time, inside the run
        cls.track = timed(orig)
    try:
        t0 = time.perf_counter()
        out = run_recording(rec, plan.model, horizons_s=(0.1, 0.5), smooth=False, log=quiet, **plan.selection,
                            **plan.vision)
        wall = time.perf_counter() - t0
    finally:
        for cls, orig in originals.items():
            cls.track = orig
    row = score(rec, out.results, skip_s)
    row["track_ms"] = 1e3 * float(np.median(spent[10:])) if len(spent) > 10 else float("nan")
    row["run_s"] = wall
    row["surface"] = "texture" if "is_point_of_interest" in out.results.extra else "markers"
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--cache", default="/tmp/membrane-markerless")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--shared", default=str(SHARED))
    ap.add_argument("--json", help="also write the rows to this file")
    args = ap.parse_args()
    cache = Path(args.cache)
    rows = {}
    if Path(args.shared, "recording.json").exists():
        rows["shared foreign-texture-4s (after 1 s)"] = run(Path(args.shared), 1.0)
    for name, look in {**TEXTURED_LOOKS, "paper (markers)": {}}.items():
        slug = "".join(c if c.isalnum() else "_" for c in name).strip("_")
        path = cache / f"{slug}-{args.seconds:g}s-seed{args.seed}"
        if not (path / "recording.json").exists():
            simulate_recording(path, preset_name="paper", seconds=args.seconds, seed=args.seed, progress=False, **look)
        rows[name] = run(path, 3.0)
        print(name, "done", flush=True)
    print("\n| recording | tracked points measured per frame | points of interest measured / visible per frame "
          "| wrong (> 1 mm) of measured | hidden measured | 1 frame mean / max | 0.1 s mean | 3-D 1 frame "
          "| 0.5 s max | rim plane | tracking ms/frame |")
    print("| --- |" + " ---: |" * 10)
    for name, r in rows.items():
        print(f"| {name} | {r['tracked_per_frame']:.1f} of {r['tracked_points']} | {r['poi_per_frame']:.1f} / "
              f"{r['poi_visible_per_frame']:.1f} | {r['wrong']} of {r['measured_at_scored']} | {r['hidden_measured']} | "
              f"{r['one_mean']:.3f} / {r['one_max']:.2f} | {r['ahead01_mean']:.3f} | {r['p3_mean']:.3f} | "
              f"{r['ahead05_max']:.2f} | {r['rim_offset_mm']:+.3f} | {r['track_ms']:.2f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
