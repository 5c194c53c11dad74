"""Step the estimator frame by frame over a tracks file.

The step object predicts, updates and reads out; the run's acquisition (finding the cardiac
fundamental in the first seconds) is a separate object the loop hands each frame to. This is what
``run_filter`` does for a whole run, written out so that a controller can do it one frame at a time.

    python examples/01_step_the_estimator.py TRACKS.npz [--lead-s 0.1]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from app.pipeline import marker_geometry
from estimator import Acquisition, MembraneEstimator, ModelParams
from formats import load_tracks


def main(tracks_path: Path, lead_s: float = 0.1, n_measurement: int = 30) -> np.ndarray:
    """Step a filter over the tracks; print and return each frame's prior at the first held-out
    marker and its prediction ``lead_s`` ahead (mm), shape (F, 2)."""
    tracks = load_tracks(tracks_path)
    geo = marker_geometry(tracks)
    n_meas = min(n_measurement, tracks.n_markers - 1)
    config = geo.config(measurement=range(n_meas), model=ModelParams(frequency="track", acquire_s=6.0))
    est, acquisition = MembraneEstimator(config), Acquisition(config)
    meas, held = list(config.measurement), n_meas           # markers 0 .. n_meas-1 measured, the next held out
    out = np.full((tracks.t.size, 2), np.nan)
    for k, t in enumerate(tracks.t):
        prior = est.estimate(t)                                  # the prediction for this frame, every marker
        u = geo.measured_mm[k, meas]
        report = est.update(u, None, t)                          # NaN: not measured this frame
        acquisition.offer(est, t, np.where(report.used, u, np.nan), u)
        ahead = est.deflection_at(est.H_markers[[held]], t + lead_s, return_std=False)
        out[k] = prior[held], ahead[0]
        if k % 72 == 0:
            print(f"t = {t:6.2f} s  marker {held}: prior {prior[held]:+.3f} mm, measured "
                  f"{geo.measured_mm[k, held]:+.3f}, {lead_s:g} s ahead {ahead[0]:+.3f}; "
                  f"cardiac {est.omegas[0] / (2 * np.pi):.3f} Hz")
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tracks_path", type=Path)
    ap.add_argument("--lead-s", type=float, default=0.1)
    ap.add_argument("--n-measurement", type=int, default=30)
    main(**vars(ap.parse_args()))
