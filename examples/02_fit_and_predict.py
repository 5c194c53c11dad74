"""Fit the model to a tracks file, then predict with the fitted model.

Maximum likelihood over the first part of the tracks (the material and the noise), the held-out
markers' error one frame ahead with the starting model and the fitted one, scored after the fit's span.

    python examples/02_fit_and_predict.py TRACKS.npz [--train-until 10]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from app.pipeline import after_fit, for_fit, marker_geometry
from estimator import ModelParams, dominant_omega, run_filter, select_measurement
from estimator.fit.identify import fit
from formats import load_tracks


def main(tracks_path: Path, train_until: float = 10.0, max_evaluations: int = 60,
         start: ModelParams | None = None) -> dict:
    """Fit ``mu``, ``sigma_w`` and ``sigma_v_mm`` of ``start`` (default: the defaults at the
    measurements' spectral peak) on the frames before ``train_until`` s; return the fitted values and
    the held-out markers' mean error one frame ahead after it, with the start and with the fit."""
    tracks = load_tracks(tracks_path)
    geo = marker_geometry(tracks)
    meas = select_measurement(tracks.n_markers, n_measurement=min(30, tracks.n_markers - 2), seed=0)
    if start is None:
        start = ModelParams(omega=dominant_omega(tracks.t, geo.measured_mm))
    res = fit(for_fit(start), lambda m: geo.config(meas, m), tracks.t, geo.measured_mm, free=("mu", "sigma_w",
              "sigma_v_mm"), train_until=train_until, n_design=4, n_local=1, max_evaluations=max_evaluations)
    fitted = after_fit(res.params, start)
    held = np.setdiff1d(np.arange(tracks.n_markers), meas)
    after = tracks.t >= train_until
    errors = {}
    for name, model in (("start", start), ("fitted", fitted)):
        run = run_filter(geo.config(meas, model), tracks.t, geo.measured_mm, horizons_s=())
        e = np.abs(run.prior_mm[np.ix_(after, held)] - geo.measured_mm[np.ix_(after, held)])
        errors[name] = float(np.nanmean(e))
    print("fitted: " + ", ".join(f"{k} = {v:.4g} ± {res.std_errors[k]:.2g}" for k, v in res.values.items()))
    print(f"held-out markers one frame ahead after {train_until:g} s: start {errors['start']:.3f} mm, "
          f"fitted {errors['fitted']:.3f} mm")
    return {"values": dict(res.values), "errors_mm": errors}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tracks_path", type=Path)
    ap.add_argument("--train-until", type=float, default=10.0)
    ap.add_argument("--max-evaluations", type=int, default=60)
    main(**vars(ap.parse_args()))
