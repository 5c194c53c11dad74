"""Identification on simulator recordings: the fit, its speed, and the calibration it gives.

    python benchmarks/identification.py REC [REC ...] [--train-until 12]

For each recording: the vision stage alone (``membrane track``: every marker predicted by its
own last measurement) gives the tracks; ``membrane fit`` fits mu, d, sigma_w, sigma_v,
sigma_theta and the fundamental on the frames before ``--train-until`` (the frequency
started from the spectrum of that span); then the filter runs over all frames with the
hand-tuned defaults and with the fitted parameters, and the frames after ``--train-until``
(never seen by the fit) are scored against the truth at the held-out markers:

- the one-frame-ahead error and 0.1 s ahead error (mean, mm);
- the calibration of the predicted sigma: the share of errors within 1 and 2 sigma
  (target after a fit: 68 +- 5 % and 95 +- 3 %);
- the smoothed reconstruction's error;
- the fit's time, its number of likelihood evaluations and the time per evaluation
  (target: <= 30 s for a 20 s recording's tracks).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from app.evaluation import evaluate
from app.pipeline import InputFacts, RunOptions, marker_geometry, resolve_plan, run_tracks, track_only
from estimator import select_measurement
from estimator.fit.identify import fit
from vision.recording import Recording


def one(path: str, train_until: float) -> dict:
    rec = Recording(path)
    quiet = lambda *a: None  # noqa: E731
    t0 = time.perf_counter()
    tracks = track_only(rec, log=quiet)
    t_track = time.perf_counter() - t0
    geo = marker_geometry(tracks)
    meas = select_measurement(tracks.n_markers, n_measurement=30, seed=0)
    defaults = resolve_plan(RunOptions(frame_states=False), InputFacts.of_recording(rec), log=quiet).model
    out = {"recording": path, "frames": int(tracks.n_frames), "track_s": t_track, "fits": {}}
    models = {"defaults": defaults}
    for objective in ("innovations", "held-out-markers"):
        t0 = time.perf_counter()
        res = fit(defaults.replace(frequency="fixed"), lambda m: geo.config(meas, m), tracks.t, geo.measured_mm,
                  train_until=train_until, objective=objective)
        out["fits"][objective] = {"seconds": time.perf_counter() - t0, "evaluations": res.n_evaluations,
                                  "values": res.values, "std_errors": res.std_errors, "warnings": res.warnings}
        models[f"fitted ({objective})"] = res.params
        models[f"fitted ({objective}), tracking"] = res.params.replace(frequency="track", acquire_s=None)
    for label, model in models.items():
        results = run_tracks(tracks, model, measurement_markers=meas, horizons_s=(1 / 72, 0.1), log=quiet).results
        ev = evaluate(results, rec.truth, skip_s=train_until, baselines=False, methods=())
        c = ev.calibration["prior_held_out"]
        cs = ev.calibration.get("smoothed_held_out")
        out[label] = {"one_frame": ev.paper_table["prior_held_out"].mean,
                      "ahead_0.1": float(np.nanmean(np.abs(results.ahead_mm[1] - ev.reference_mm)[ev.rows][:, ~results.is_measurement])),
                      "within_1": c.within_1sigma, "within_2": c.within_2sigma,
                      "smoothed": ev.reconstruction.get("smoothed_held_out").mean if "smoothed_held_out" in ev.reconstruction else None,
                      "smoothed_within_1": cs.within_1sigma if cs else None,
                      "smoothed_within_2": cs.within_2sigma if cs else None,
                      "nis": ev.consistency.summary(ev.rows)["mean_nis_per_dof"]}
    return out


def report(rows: list[dict], train_until: float) -> str:
    lines = [f"## Identification on simulator recordings (fit on t < {train_until:g} s, scored after it, held-out "
             "markers, against the truth)", "",
             "| recording | parameters | 1 frame ahead (mm) | 0.1 s ahead (mm) | within 1 sigma | within 2 sigma | "
             "smoothed now (mm) | smoothed within 1 / 2 sigma | NIS / m |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        for label in [k for k in r if k.startswith(("defaults", "fitted"))]:
            m = r[label]
            sm = "n/a" if m["smoothed"] is None else f"{m['smoothed']:.3f}"
            sc = ("n/a" if m["smoothed_within_1"] is None else
                  f"{100 * m['smoothed_within_1']:.1f} / {100 * m['smoothed_within_2']:.1f} %")
            lines.append(f"| {r['recording']} | {label} | {m['one_frame']:.3f} | {m['ahead_0.1']:.3f} | "
                         f"{100 * m['within_1']:.1f} % | {100 * m['within_2']:.1f} % | {sm} | {sc} | {m['nis']:.2f} |")
    lines += ["", "| recording | objective | frames | tracking (s) | fit (s) | evaluations | ms per evaluation | fitted |",
              "| --- | --- | ---: | ---: | ---: | ---: | ---: | --- |"]
    for r in rows:
        for objective, f in r["fits"].items():
            fitted = ", ".join(f"{k}={v:.4g}" for k, v in f["values"].items())
            lines.append(f"| {r['recording']} | {objective} | {r['frames']} | {r['track_s']:.1f} | {f['seconds']:.1f} | "
                         f"{f['evaluations']} | {1000 * f['seconds'] / max(f['evaluations'], 1):.1f} | {fitted} |")
            lines += [f"|  | warnings: {w} | | | | | | |" for w in f["warnings"] if "rho is fixed" not in w]
    return "\n".join(lines)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recordings", nargs="+")
    ap.add_argument("--train-until", type=float, default=12.0)
    a = ap.parse_args()
    print(report([one(p, a.train_until) for p in a.recordings], a.train_until))
