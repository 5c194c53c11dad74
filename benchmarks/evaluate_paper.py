"""The paper's configuration end to end, and the real heart-phantom data.

    python benchmarks/evaluate_paper.py [--recording REC] [--seed 0] [--report DIR]

Generates a 20 s ``paper`` recording (unless one is given), runs ``membrane run`` on it with
the paper's parameters (M = N = 3, 30 collocation points of 40 markers, mu, d, rho of the
preset), the full vision stage in the loop, and prints the paper's table beside ours (the
paper: mean 1.39 mm, maximum 6.8 mm at non-collocation points, 15 of 30 measurements
available). Targets on the ``paper`` preset: mean <= 0.3 mm and maximum <= 1.5 mm one frame
ahead at held-out markers, mean <= 0.5 mm 100 ms ahead. Then the heart-phantom evaluation
(:mod:`app.heart`), read from ``../shared/data/heart-phantom`` (it says so when absent).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from heart_phantom import HEART, evaluate_heart_phantom, format_heart_report

from app.evaluation import evaluate, print_table, write_report
from app.pipeline import InputFacts, RunOptions, resolve_plan, run_recording
from vision.recording import Recording


def main(recording: str | None, seed: int, report: str) -> None:
    if recording is None:
        from simulator import simulate_recording

        recording = str(Path(tempfile.mkdtemp()) / f"paper20-seed{seed}")
        simulate_recording(recording, preset_name="paper", seconds=20.0, seed=seed)
    rec = Recording(recording)
    t0 = time.perf_counter()
    quiet = lambda *a: None  # noqa: E731
    paper = RunOptions(preset="paper", frequency="fixed", acquire_s="off", frame_states=False)   # the paper's system
    model = resolve_plan(paper, InputFacts.of_recording(rec), log=quiet).model
    run = run_recording(rec, model, n_measurement=30, seed=seed, horizons_s=(0.05, 0.1, 0.2, 0.5), log=quiet)
    print(f"membrane run: {rec.n_frames} frames in {time.perf_counter() - t0:.1f} s")
    ev = evaluate(run.results, rec.truth)
    path = write_report(run.results, ev, report, title=f"The paper's configuration on {recording}")
    print_table(ev)
    p = ev.paper_table["prior_held_out"]
    ahead = ev.scores("estimator (augmented)", 0.1).held_out
    print(f"\ntargets: one frame ahead mean {p.mean:.3f} <= 0.3 mm: {p.mean <= 0.3}; max {p.max:.3f} <= 1.5 mm: "
          f"{p.max <= 1.5}; 100 ms ahead mean {ahead.mean:.3f} <= 0.5 mm: {ahead.mean <= 0.5}")
    if HEART.is_file():
        res = evaluate_heart_phantom(HEART)
        text = format_heart_report(res)
        print("\n" + text)
        with open(path, "a") as f:
            f.write("\n" + text)
    else:
        print(f"\nheart-phantom data absent at {HEART}: that part of the evaluation was not run")
    print(f"\nwrote {path}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recording")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--report", default="artifacts/evaluation")
    a = ap.parse_args()
    main(a.recording, a.seed, a.report)
