"""Frequency tracking: the EKF in the filter's state against a separate spectral tracker.

    python benchmarks/frequency_trackers.py [TRACKS.npz --truth truth.npz]

The choice the adaptive-excitation issue asks to justify. On the same measurements:

- **EKF** (``frequency="track"``, what ``membrane run`` does): the frequency deviations are
  states of the filter, updated by every measurement through the Jacobian of the oscillator
  bank, with a standard deviation;
- **spectral tracker**: a separate tracker feeding a fixed-frequency filter. Every
  ``--every`` seconds it finds the fundamental in the last ``--window`` seconds of
  measurements (:func:`estimator.find_fundamentals`, the same search as the acquisition) and
  moves the filter's reference frequency there, keeping the oscillators' phases (as the EKF's
  rebinning does);
- **fixed** at the frequency found in the first 6 s (no tracking), for reference.

Default data: a 20 s simulated drift of the heart rate 1.0 -> 1.3 Hz (the ``drift`` preset's
FEM physics at the markers, 0.05 mm noise, half the measurements missing), or a tracks file
with its truth. Scored after 8 s at the held-out markers: one frame and 0.5 s ahead, and the
cardiac frequency against the truth's law.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from app.pipeline import make_config
from estimator import MembraneEstimator, ModelParams, find_fundamentals, select_measurement
from estimator.run.filter_run import FilterRecorder, one_blas_thread


def _simulated(seconds: float = 20.0, seed: int = 0):
    from simulator.simulate import build_scene, run_physics

    scene = build_scene("drift", seed=seed, fem_h_mm=3.0, spin_up_s=3.0)
    p = scene.preset
    t = np.arange(int(seconds * p.fps)) / p.fps
    fields, _ = run_physics(scene, t, progress=False)
    u = fields @ scene.mesh.interpolation(scene.marker_xy).T.toarray()
    rng = np.random.default_rng(seed)
    meas = u + rng.normal(0, 0.05, u.shape)
    meas[rng.uniform(size=u.shape) < 0.5] = np.nan
    law = p.heart_hz + (p.heart_hz_end - p.heart_hz) * t / t[-1]
    return t, meas, u, scene.marker_xy, scene.frame, law, p


def run(config, t, measured, *, tracker=None, every_s=1.0, window_s=6.0):
    """Frame by frame; with ``tracker='spectral'`` the reference frequency is re-found every
    ``every_s`` from the last ``window_s`` of measurements."""
    est = MembraneEstimator(config, backend="numpy")
    rec = FilterRecorder(est, t.size)
    meas = list(config.measurement)
    next_t = t[0] + window_s
    with one_blas_thread():
        for k in range(t.size):
            rec.predict(k, est, t[k])
            rec.update(k, est, measured[k], t[k])
            if tracker == "spectral" and t[k] >= next_t:
                next_t = t[k] + every_s
                w = t > t[k] - window_s
                try:
                    found = find_fundamentals(t[w], measured[w][:, meas])
                    est.move_reference([2 * np.pi * found.cardiac_hz, est.omega_ref[1]])
                    rec.omega_ref[k] = est.omega_ref
                    rec.omega_hz[k, 0] = found.cardiac_hz
                except ValueError:
                    pass
    return rec.finish(est, t, (1 / 72, 0.5))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--every", type=float, default=1.0)
    ap.add_argument("--window", type=float, default=6.0)
    a = ap.parse_args()
    t, measured, truth, xy, frame, law, p = _simulated()
    n = measured.shape[1]
    meas = select_measurement(n, n_measurement=30, seed=0)
    held = np.setdiff1d(np.arange(n), meas)
    first = find_fundamentals(t[t < 6], measured[t < 6][:, list(meas)]).cardiac_hz
    material = dict(mu=p.mu, d=p.d)
    rows = t >= 8.0
    print(f"drift preset at the markers (FEM), {t.size} frames; found in the first 6 s: {first:.3f} Hz "
          f"(truth {law[0]:.3f} -> {law[-1]:.3f} Hz)\n")
    print("| tracker | material | 1 frame (mm) | 0.5 s (mm) | mean / max frequency error after 8 s | run (s) |")
    print("| --- | --- | ---: | ---: | ---: | ---: |")
    for mat_label, mat in (("defaults", {}), ("the simulator's", material)):
        for label, model, tracker in (
                ("fixed at the first 6 s", ModelParams(omega=2 * np.pi * first, frequency="fixed", **mat), None),
                ("spectral, separate", ModelParams(omega=2 * np.pi * first, frequency="fixed", **mat), "spectral"),
                ("EKF in the state", ModelParams(omega=2 * np.pi * first, frequency="track", **mat), None)):
            cfg = make_config(xy, frame, meas, model)
            t0 = time.perf_counter()
            r = run(cfg, t, measured, tracker=tracker, every_s=a.every, window_s=a.window)
            sec = time.perf_counter() - t0
            e = [float(np.nanmean(np.abs(r.ahead_mm[h] - truth)[rows][:, held])) for h in range(2)]
            # the frequency in use at each frame: the reference plus the tracked deviation
            f = (r.omega_ref[:, 0] / (2 * np.pi)) if tracker == "spectral" else r.omega_hz[:, 0]
            fe = np.abs(f[rows] / law[rows] - 1)
            print(f"| {label} | {mat_label} | {e[0]:.3f} | {e[1]:.3f} | {100 * fe.mean():.2f} / {100 * fe.max():.2f} % "
                  f"| {sec:.1f} |")


if __name__ == "__main__":
    main()
