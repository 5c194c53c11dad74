"""The adaptive excitation on a recording whose heart rate drifts: no frequency given.

    python benchmarks/excitation.py [REC] [--params fitted.json]

REC defaults to a 20 s ``drift`` recording (heart rate 1.0 -> 1.3 Hz, respiratory modulation
at 0.25 Hz), generated when absent. The whole pipeline runs (vision in the loop), with the
recording's ``excitation_hz`` hint ignored, in these configurations:

- fixed frequency at the preset's 0.653 Hz guess (version 0.1: the user had to know it);
- fixed at the frequency found in the first 6 s;
- found in the first 6 s, then tracked (EKF; the default of ``membrane run``);
- the same with the recording's simulated material (mu = 1500, d = 0.15) or ``--params``.

Scored after 3 s at the held-out markers against the truth: one frame and 0.5 s ahead (targets
0.12 mm and 0.25 mm), and the tracked cardiac frequency against the simulator's law.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from app.evaluation import evaluate
from app.pipeline import frequency_policy, read_params, run_recording
from estimator import ModelParams
from vision.recording import Recording


def main(path: str | None, params: str | None) -> None:
    if path is None:
        from simulator import simulate_recording

        path = str(Path(tempfile.mkdtemp()) / "drift20")
        simulate_recording(path, preset_name="drift", seconds=20.0, seed=0)
    rec = Recording(path)
    quiet = lambda *a: None  # noqa: E731
    truth_hz = None
    if rec.truth is not None and getattr(rec.truth, "t", None) is not None:
        t = rec.t
        truth_hz = 1.0 + 0.3 * (t - t[0]) / (t[-1] - t[0])          # the drift preset's law
    configs = {
        "fixed 0.653 Hz (version 0.1)": ModelParams(omega=2 * math.pi * 0.653, frequency="fixed"),
        "found in 6 s, then fixed": frequency_policy(ModelParams(frequency="fixed"), None, acquire_s=6.0, log=quiet),
        "found in 6 s, tracked": frequency_policy(ModelParams(frequency="track"), None, acquire_s=6.0, log=quiet),
        "found, tracked, material of the simulator": frequency_policy(
            ModelParams(frequency="track", mu=1500.0, d=0.15), None, acquire_s=6.0, log=quiet),
    }
    if params:
        configs[f"found, tracked, {params}"] = frequency_policy(
            read_params(params).replace(frequency="track"), None, acquire_s=6.0, log=quiet)
    print(f"| {rec.path} | 1 frame ahead (mm) | 0.5 s ahead (mm) | cardiac Hz at 5 / 10 / 19.9 s | "
          "max frequency error after 8 s | run (s) |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for label, model in configs.items():
        t0 = time.perf_counter()
        run = run_recording(rec, model, n_measurement=30, seed=0, horizons_s=(1 / 72, 0.5), log=quiet, smooth=False)
        sec = time.perf_counter() - t0
        res = run.results
        ev = evaluate(res, rec.truth, skip_s=3.0, baselines=False, methods=())
        held = ~res.is_measurement
        e = [float(np.nanmean(np.abs(res.ahead_mm[h] - ev.reference_mm)[ev.rows][:, held])) for h in range(2)]
        f = res.omega_hz[:, 0]
        at = [f[int(np.searchsorted(rec.t, s))] for s in (5.0, 10.0, 19.9)]
        ferr = "n/a"
        if truth_hz is not None:
            late = rec.t >= 8.0
            ferr = f"{100 * np.max(np.abs(f[late] / truth_hz[late] - 1)):.2f} %"
        print(f"| {label} | {e[0]:.3f} | {e[1]:.3f} | {at[0]:.3f} / {at[1]:.3f} / {at[2]:.3f} | {ferr} | {sec:.0f} |")
    if truth_hz is not None:
        print("\ntrue cardiac frequency at 5 / 10 / 19.9 s: "
              + " / ".join(f"{truth_hz[int(np.searchsorted(rec.t, s))]:.3f}" for s in (5.0, 10.0, 19.9)))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording", nargs="?")
    ap.add_argument("--params")
    a = ap.parse_args()
    main(a.recording, a.params)
