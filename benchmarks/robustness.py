"""The whole pipeline on the simulator's robustness matrix: what another lab's rig changes.

    python benchmarks/robustness.py [--seconds 12] [--cache DIR] [--only NAME ...] [--before] [--model n_te=2 ...]

Each variant of :data:`simulator.ROBUSTNESS_MATRIX` (the rim's look and the plate, lighting,
the markers' size, contrast and print, the instruments, blur and noise, resolution and frame
rate) is rendered once into ``--cache`` (default ``/tmp/membrane-robustness``; reused when
there), then run as ``membrane run`` runs a recording: the rim, the marker map, model-guided
tracking, the estimator with the recording's frequency hint as a starting guess, tracked.
Scored against the simulator's truth:

- rim plane: offset of the vision's plane from the true one along the normal, its tilt, and
  the same for the plane the results report (the rim moved by the filter's residual frame
  states, :func:`app.pipeline.reported_frame`);
- hidden markers measured: measurements of a marker that the truth says is not wholly visible
  in both cameras, as a fraction of all measurements; visible markers missed;
- 3-D error of the measurements: median, 99th percentile, maximum, and the count beyond 2 mm;
- identity swaps (a measurement nearer another true marker, or > 4 mm from its own);
- held-out markers: prediction error one frame and 0.1 s ahead (mean, max), after 3 s, and
  the fraction of one-frame errors within one and two predicted sigma (68 % and 95 % are
  honest; the results' sigma, scaled by the run's innovations, estimator.run.calibration);
- 0.5 s ahead: mean and max at the held-out markers, the max at every marker, and both leads'
  errors within one and two of their own sigma (the results' ``ahead_std_mm``).

``--before`` runs version 0.2's configuration: no gate, no frame states, no
surround check of the measured markers.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from app.evaluation import evaluate
from app.pipeline import InputFacts, RunOptions, frequency_policy, resolve_plan, run_recording
from estimator import ModelParams
from simulator import ROBUSTNESS_MATRIX, simulate_recording
from vision.accuracy import match_markers_to_truth, tracking_accuracy
from vision.recording import Recording


def plane_errors(center, normal, truth) -> tuple[float, float]:
    """Signed offset (mm, along the true normal) of a plane through ``center`` from the true
    rim plane at the true centre, and the angle between the normals (degrees)."""
    nt = np.asarray(truth.membrane_normal, float)
    ct = np.asarray(truth.membrane_center_mm, float)
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    if n @ nt < 0:
        n = -n
    # the plane's height above the true one, where the true normal through the true centre meets it
    off = float((center - ct) @ n / (nt @ n))
    return off, float(np.degrees(np.arccos(np.clip(n @ nt, -1, 1))))


def score(rec: Recording, run, seconds_skip: float = 3.0) -> dict:
    truth = rec.truth
    res, fr, rim = run.results, run.results.frame, run.tracks.frame
    out: dict = {}
    out["rim_offset_mm"], out["rim_tilt_deg"] = plane_errors(rim.center_mm, rim.normal, truth)
    if run.config.frame_states:    # the plane the results report: the rim moved by the residual frame states
        out["rim_offset_corrected_mm"], out["rim_tilt_corrected_deg"] = plane_errors(fr.center_mm, fr.normal, truth)
    out["radius_error_mm"] = float(fr.radius_mm - truth.radius_mm)
    # a markerless recording's truth is at its points of interest: the tracking is scored there
    poi = np.asarray(res.extra.get("is_point_of_interest", np.zeros(res.n_markers, bool)), bool)
    cols = np.flatnonzero(poi) if poi.any() else np.arange(res.n_markers)
    acc = tracking_accuracy(fr, res.marker_xy_mm[cols], run.tracks.position_mm[:, cols], truth)
    out["hidden_measured_pct"] = 100 * acc["hidden_measured_fraction"]
    out["visible_missed_pct"] = 100 * (1 - acc["detection_rate"])
    out["swaps"] = acc["swaps"]
    ids = match_markers_to_truth(fr, res.marker_xy_mm[cols], truth)
    pos = run.tracks.position_mm[:, cols]
    ok = ids >= 0
    err = np.linalg.norm(pos[:, ok] - truth.position_mm[:, ids[ok]], axis=2)
    e = err[np.isfinite(err)]
    out["err3d_median_mm"] = float(np.median(e)) if e.size else math.nan
    out["err3d_p99_mm"] = float(np.percentile(e, 99)) if e.size else math.nan
    out["err3d_max_mm"] = float(e.max()) if e.size else math.nan
    out["beyond_2mm"] = int((e > 2.0).sum())
    # the measurements that reached the filter (gate passed) and were more than 2 mm off
    used = res.used if res.used is not None else np.isfinite(res.measured_mm)
    err_used = np.where(used[:, cols][:, ok], err, np.nan)
    out["beyond_2mm_used"] = int((err_used > 2.0).sum())
    out["gate_rejected_pct"] = float(100 * res.rejected.sum() / max(np.isfinite(res.measured_mm[:, res.is_measurement]).sum(), 1))
    ev = evaluate(res, truth, skip_s=seconds_skip, baselines=False, methods=())
    one = ev.paper_table["prior_held_out"]
    out["held_1f_mean_mm"], out["held_1f_max_mm"] = one.mean, one.max
    out["held_100ms_mean_mm"] = None
    h = np.asarray(res.horizons_s)
    for lead, key in ((0.1, "100ms"), (0.5, "500ms")):
        if not (h.size and np.min(np.abs(h - lead)) < 1e-9):
            continue
        j = int(np.argmin(np.abs(h - lead)))
        rows = ev.rows
        held = ~res.is_measurement
        d = np.abs(res.ahead_mm[j][rows][:, held] - ev.reference_mm[rows][:, held])
        out[f"held_{key}_mean_mm"] = float(np.nanmean(d))
        out[f"held_{key}_max_mm"] = float(np.nanmax(d))
        out[f"all_{key}_max_mm"] = float(np.nanmax(np.abs(res.ahead_mm[j][rows] - ev.reference_mm[rows])))
        cal = ev.calibration.get(f"ahead_{lead:g}_s_held_out")      # the prediction's own sigma (ahead_std_mm)
        if cal is not None and cal.within_1sigma is not None:
            out[f"ahead_{key}_within_1sigma_pct"] = 100 * cal.within_1sigma
            out[f"ahead_{key}_within_2sigma_pct"] = 100 * cal.within_2sigma
    cal = ev.calibration.get("prior_held_out")
    out["within_1sigma_pct"] = None if cal is None or cal.within_1sigma is None else 100 * cal.within_1sigma
    out["within_2sigma_pct"] = None if cal is None or cal.within_2sigma is None else 100 * cal.within_2sigma
    # the distribution of |error| / sigma at the held-out markers, one frame ahead
    held = ~res.is_measurement
    z = np.abs(res.prior_mm - ev.reference_mm)[ev.rows][:, held] / res.prior_std_mm[ev.rows][:, held]
    z = z[np.isfinite(z)]
    out["z_quantiles"] = [float(q) for q in np.percentile(z, [25, 50, 68.3, 90, 95.4, 99])] if z.size else None
    return out


def run_variant(name: str, overrides: dict, cache: Path, seconds: float, before: bool, seed: int = 0,
                model_changes: dict | None = None) -> dict:
    slug = "".join(c if c.isalnum() else "_" for c in name).strip("_")
    path = cache / f"{slug}-{seconds:g}s-seed{seed}"
    if not (path / "recording.json").exists():
        t0 = time.perf_counter()
        simulate_recording(path, preset_name="paper", seconds=seconds, seed=seed, progress=False, **overrides)
    # (a textured look's points of interest are scored as its held-out markers: benchmarks/markerless.py
    # has the markerless columns)
        print(f"  rendered {name} in {time.perf_counter() - t0:.0f} s", flush=True)
    rec = Recording(path)
    quiet = lambda *a: None  # noqa: E731
    if before:
        model = frequency_policy(ModelParams(frequency="track", gate_probability=None), hint_hz=rec.meta.excitation_hz,
                                 acquire_s=6.0, log=quiet)
    else:
        model = resolve_plan(RunOptions(), InputFacts.of_recording(rec), log=quiet).model     # the defaults
    if model_changes:
        model = model.replace(**model_changes)
    t0 = time.perf_counter()
    run = run_recording(rec, model, horizons_s=(0.1, 0.5), smooth=False, log=quiet,
                        tracker_options={"surround_check": False} if before else None)
    out = score(rec, run)
    out["hidden_truth_pct"] = float(100 * (~(rec.truth.visible_left & rec.truth.visible_right)).mean())
    out["run_s"] = time.perf_counter() - t0
    return out


COLUMNS = [
    ("rim offset / corrected (mm)", lambda r: f"{r['rim_offset_mm']:+.3f} / "
     + (f"{r['rim_offset_corrected_mm']:+.3f}" if "rim_offset_corrected_mm" in r else "-")),
    ("tilt / corrected (deg)", lambda r: f"{r['rim_tilt_deg']:.3f} / "
     + (f"{r['rim_tilt_corrected_deg']:.3f}" if "rim_tilt_corrected_deg" in r else "-")),
    ("hidden (truth)", lambda r: f"{r['hidden_truth_pct']:.0f} %"),
    ("hidden measured", lambda r: f"{r['hidden_measured_pct']:.2f} %"),
    ("visible missed", lambda r: f"{r['visible_missed_pct']:.1f} %"),
    ("3-D error median / p99 / max (mm)", lambda r: f"{r['err3d_median_mm']:.3f} / {r['err3d_p99_mm']:.2f} / "
                                                    f"{r['err3d_max_mm']:.1f}"),
    ("> 2 mm: measured / used", lambda r: f"{r['beyond_2mm']} / {r['beyond_2mm_used']}"),
    ("swaps", lambda r: str(r["swaps"])),
    ("held-out 1 frame mean / max (mm)", lambda r: f"{r['held_1f_mean_mm']:.3f} / {r['held_1f_max_mm']:.2f}"),
    ("0.1 s mean (mm)", lambda r: "-" if r["held_100ms_mean_mm"] is None else f"{r['held_100ms_mean_mm']:.3f}"),
    ("within 1 sigma", lambda r: "-" if r["within_1sigma_pct"] is None else f"{r['within_1sigma_pct']:.0f} %"),
    ("within 2 sigma", lambda r: "-" if r.get("within_2sigma_pct") is None else f"{r['within_2sigma_pct']:.0f} %"),
    ("0.5 s mean / max, max at all markers (mm)", lambda r: "-" if "held_500ms_mean_mm" not in r else
     f"{r['held_500ms_mean_mm']:.3f} / {r['held_500ms_max_mm']:.2f}, {r['all_500ms_max_mm']:.2f}"),
    ("σ ahead within 1 / 2 σ: 0.1 s; 0.5 s", lambda r: "-" if "ahead_500ms_within_1sigma_pct" not in r else
     f"{r['ahead_100ms_within_1sigma_pct']:.0f} / {r['ahead_100ms_within_2sigma_pct']:.0f} %; "
     f"{r['ahead_500ms_within_1sigma_pct']:.0f} / {r['ahead_500ms_within_2sigma_pct']:.0f} %"),
]


def print_table(rows: dict) -> None:
    print("| variant | " + " | ".join(c for c, _ in COLUMNS) + " |")
    print("| --- |" + " ---: |" * len(COLUMNS))
    for name, r in rows.items():
        if "failed" in r:
            print(f"| {name} | failed: {r['failed']} |" + " |" * (len(COLUMNS) - 1))
        else:
            print(f"| {name} | " + " | ".join(f(r) for _, f in COLUMNS) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--cache", default="/tmp/membrane-robustness")
    ap.add_argument("--only", nargs="*", help="variant names (default: all)")
    ap.add_argument("--before", action="store_true", help="version 0.2's configuration")
    ap.add_argument("--json", help="also write the rows to this file")
    ap.add_argument("--model", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="changes of the model's parameters, e.g. n_te=2 (numbers as numbers)")
    args = ap.parse_args()
    changes = {}
    for item in args.model:
        key, _, value = item.partition("=")
        try:
            changes[key] = json.loads(value)
        except json.JSONDecodeError:
            changes[key] = value
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    rows = {}
    for name, ov in ROBUSTNESS_MATRIX.items():
        if args.only and name not in args.only:
            continue
        try:
            rows[name] = run_variant(name, ov, cache, args.seconds, args.before, model_changes=changes)
        except ValueError as e:                      # the pipeline refused the recording: say why
            rows[name] = {"failed": str(e)}
        print(f"{name}: " + json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in rows[name].items()}),
              flush=True)
    print()
    print_table(rows)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
