"""An hour-long run: speed, memory, and a filter that stays positive definite and finite.

    python benchmarks/soak.py [--minutes 60] [--out DIR]

Tracks of an hour at 72 fps (259,200 frames), 40 markers, about half of them missing in any
frame, 0.1 mm noise: the paper's membrane in its first two modes, driven at a heart rate that
wanders 0.9-1.2 Hz, with 1 % outliers and a 30 s pause in the middle. They go through
``membrane run``'s pipeline (``run_tracks``: frequency found in the first 6 s, then tracked;
without the smoother unless ``--smooth``) and the results are written.

Reported: frames per second, peak memory (the process's maximum resident set), the results
file's size per hour, whether every output is finite and every standard deviation positive
(the covariance stayed positive definite), the health monitor's events, and the held-out error in the first and the last
ten minutes (no drift).
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from app.pipeline import InputFacts, RunOptions, resolve_plan, run_tracks
from estimator import ModalBasis
from formats import MembraneFrame, Tracks, save_results


def make_tracks(minutes: float, fps: float = 72.0, n: int = 40, seed: int = 0):
    rng = np.random.default_rng(seed)
    a = 60.0
    frame = MembraneFrame.from_plane([0.0, 0.0, 300.0], [0.05, -0.1, -1.0], a)
    r = a * np.sqrt(rng.uniform(0.02, 0.8, n))
    phi = rng.uniform(-np.pi, np.pi, n)
    F = int(minutes * 60 * fps)
    t = np.arange(F) / fps
    t[F // 2:] += 30.0                                               # a pause in the middle
    f_hz = 1.05 + 0.15 * np.sin(2 * np.pi * t / 300.0)               # the rate wanders over 5 min
    phase = 2 * np.pi * np.concatenate([[0.0], np.cumsum(f_hz[1:] * np.diff(t))])
    basis = ModalBasis(2, 1, a)
    psi = basis.values(r, phi)                                        # (n, 6)
    u = (6.0 * np.sin(phase)[:, None] * psi[None, :, 0] + 1.5 * np.sin(2 * phase + 0.7)[:, None] * psi[None, :, 1])
    xy = np.column_stack([r * np.cos(phi), r * np.sin(phi)])
    meas = u + rng.normal(0, 0.1, u.shape)
    outlier = rng.uniform(size=u.shape) < 0.01
    meas[outlier] += rng.normal(0, 5.0, outlier.sum())
    pos = frame.to_world(np.broadcast_to(xy, (F, n, 2)), meas)
    pos[rng.uniform(size=(F, n)) < 0.5] = np.nan
    return Tracks(t, pos, frame), u


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--out", default=None, help="folder for the results file (default: a temporary one)")
    ap.add_argument("--smooth", action="store_true", help="also the RTS smoother (24 F n^2 bytes: it declines an "
                                                          "hour, whose 53 states would need 17 GB)")
    a = ap.parse_args()
    t0 = time.perf_counter()
    tracks, truth = make_tracks(a.minutes)
    print(f"{tracks.n_frames} frames ({a.minutes:g} min) made in {time.perf_counter() - t0:.1f} s")
    model = resolve_plan(RunOptions(changes={"gate_probability": 0.999}, frame_states=False),
                         InputFacts("tracks", tracks.t), log=lambda *x: None).model
    notes = []
    t0 = time.perf_counter()
    run = run_tracks(tracks, model, n_measurement=30, seed=0, horizons_s=(1 / 72, 0.1), log=notes.append,
                     smooth=a.smooth)
    sec = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out = Path(a.out or tempfile.mkdtemp()) / "soak_results.npz"
    t1 = time.perf_counter()
    save_results(out, run.results)
    size = out.stat().st_size
    res, fr = run.results, run.filter
    held = ~res.is_measurement
    F = tracks.n_frames
    ten = int(10 * 60 * 72)
    first = np.nanmean(np.abs(res.prior_mm[720:ten][:, held] - truth[720:ten][:, held]))
    last = np.nanmean(np.abs(res.prior_mm[-ten:][:, held] - truth[-ten:][:, held]))
    finite = all(np.isfinite(x).all() for x in (res.prior_mm, res.posterior_mm, res.prior_std_mm)) and bool(
        (res.prior_std_mm > 0).all())
    print(f"run: {sec:.1f} s, {F / sec:,.0f} frames/s ({F / 72 / sec:.0f}x real time); peak memory {peak:,.0f} MB")
    print(f"results file {size / 1e6:.0f} MB ({size / 1e6 / (a.minutes / 60):.0f} MB per hour), written in "
          f"{time.perf_counter() - t1:.1f} s")
    print(f"all outputs finite: {finite}; pauses re-initialised after t = {[round(float(g), 2) for g in fr.gaps]}; health "
          f"events: {len(fr.health_events)}" + (f" (first: {fr.health_events[0]})" if fr.health_events else ""))
    print(f"held-out error one frame ahead: first 10 min {first:.3f} mm, last 10 min {last:.3f} mm")
    print(f"tracked heart rate at the end {fr.omega_hz[-1, 0]:.4f} Hz")
    for n in notes:
        print(f"note: {n}")


if __name__ == "__main__":
    main()
