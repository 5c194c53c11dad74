"""Evaluation on the real beating-heart phantom trajectories (``shared/data/heart-phantom``).

    python benchmarks/heart_phantom.py [TRACKS]

Four points on a phantom heart, 750 samples, 25 Hz assumed (the source does not say),
already in the tracks format (marker 0 is the point of interest, POI). The membrane model
predicts only the displacement along the normal of the plane fitted through the points'
mean positions, so every method is scored on that component (the lateral motion, which a
heart has and the model does not, is not scored; say so when quoting the numbers).

Protocol of the data's source (Zhang et al., IEEE SPL 2022): online prediction 1, 10, 20
and 40 samples ahead, scored over samples 600-749. The membrane model's material and noise
parameters are chosen on samples before 600 only (a small grid, scored on samples
300-599), then run online over all samples.

(a) Prediction of each point, the model measuring all four points; baselines last value,
    mean value, per-point Fourier series and autoregressive predictor.
(b) Reconstruction of the POI from the three others with the membrane model (POI held
    out), against a linear regression of the POI on the three others fitted on samples
    before 600 (a data-driven baseline the model does not get) and their mean.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

import sys
from pathlib import Path

from app.evaluation.baselines import at_horizons, baseline_predictions
from app.pipeline import make_config, marker_geometry
from estimator import ModelParams, dominant_omega, run_filter
from formats import load_tracks

__all__ = ["evaluate_heart_phantom", "format_heart_report", "STEPS", "SCORE_FROM", "HEART"]

HEART = Path(__file__).resolve().parents[2] / "shared" / "data" / "heart-phantom" / "tracks.npz"

STEPS = (1, 10, 20, 40)
SCORE_FROM = 600


def _scores(pred_hfm: np.ndarray, ref: np.ndarray, columns, rows) -> list[dict]:
    out = []
    for h in range(pred_hfm.shape[0]):
        e = (pred_hfm[h][rows][:, columns] - ref[rows][:, columns]).ravel()
        e = e[np.isfinite(e)]
        out.append({"mae": float(np.abs(e).mean()) if e.size else None,
                    "rmse": float(np.sqrt((e**2).mean())) if e.size else None, "n": int(e.size)})
    return out


def _model_grid(omega: float, radius: float):
    k1 = 2.405 / radius
    for ratio, decay, sw, n_tp, st in itertools.product((1.5, 3.0, 6.0), (2.0, 8.0, 30.0), (0.5, 2.0, 8.0),
                                                        (4, 8), (0.5, 4.0)):
        w1 = ratio * omega
        rho = 0.08
        yield dict(mu=rho * (w1 / k1) ** 2, d=rho * decay, rho=rho, sigma_w=sw, n_tp=n_tp, sigma_theta=st)


def evaluate_heart_phantom(path) -> dict:
    """All numbers of the heart-phantom evaluation (see the module docstring)."""
    tracks = load_tracks(path)
    t = tracks.t
    geo = marker_geometry(tracks)
    frame, xy, u = geo.frame, geo.xy_mm, geo.measured_mm
    dt = float(np.median(np.diff(t)))
    horizons = tuple(s * dt for s in STEPS)
    train = t < t[SCORE_FROM]
    omega = dominant_omega(t[train], u[train])
    rows = np.arange(t.size) >= SCORE_FROM
    tune_rows = (np.arange(t.size) >= 300) & train
    common = ModelParams(M=1, N=1, omega=omega, n_te=1, sigma_v_mm=0.1, method="augmented")

    def best(meas, target_cols):
        """The grid point with the smallest one-step error on the training rows."""
        scores = []
        for g in _model_grid(omega, frame.radius_mm):
            try:
                cfg = make_config(xy, frame, meas, common.replace(**g))
            except ValueError:
                continue
            out = run_filter(cfg, t, u, horizons_s=horizons[:1])
            e = np.abs(out.ahead_mm[0][tune_rows][:, target_cols] - u[tune_rows][:, target_cols])
            scores.append((float(np.nanmean(e)), g))
        return min(scores, key=lambda s: s[0])

    all4 = np.arange(4)
    res: dict = {"omega_hz": omega / (2 * math.pi), "radius_mm": frame.radius_mm, "steps": list(STEPS),
                 "score_from": SCORE_FROM, "dt_s": dt,
                 "deflection_std_mm": u[rows].std(axis=0).tolist()}
    # (a) prediction of each point
    _, g_a = best(tuple(all4), all4)
    cfg = make_config(xy, frame, tuple(all4), common.replace(**g_a))
    model = run_filter(cfg, t, u, horizons_s=horizons).ahead_mm
    a = {"membrane model": _scores(model, u, all4, rows)}
    # at 25 Hz two periods are only 33 samples: the Fourier fit gets four periods, AR 250 samples
    for name, pred in baseline_predictions(t, u, horizons, omega=omega, fourier_window_periods=4.0,
                                           ar_window=250).items():
        a[name] = _scores(pred, u, all4, rows)
    res["prediction"] = a
    res["prediction_params"] = {k: float(v) for k, v in g_a.items()}
    # (b) the POI from the other three
    others = (1, 2, 3)
    _, g_b = best(others, np.array([0]))
    cfg = make_config(xy, frame, others, common.replace(**g_b))
    out = run_filter(cfg, t, u, horizons_s=(0.0,) + horizons)
    b = {"membrane model": _scores(out.ahead_mm, u, np.array([0]), rows)}
    A = np.column_stack([u[:, 1:4], np.ones(t.size)])
    ok = train & np.all(np.isfinite(A), axis=1) & np.isfinite(u[:, 0])
    coef = np.linalg.lstsq(A[ok], u[ok, 0], rcond=None)[0]
    lin = A @ coef
    mean3 = u[:, 1:4].mean(axis=1)
    for name, sig in (("linear regression on the 3 others (fitted on samples < 600)", lin),
                      ("mean of the 3 others", mean3)):
        # the reconstruction now, then held for each horizon
        arr = np.concatenate([sig[None, :, None], at_horizons(t, sig[:, None], horizons)], axis=0)
        b[name] = _scores(arr, u[:, :1], np.array([0]), rows)
    res["reconstruction"] = b
    res["reconstruction_params"] = {k: float(v) for k, v in g_b.items()}
    return res


def format_heart_report(res: dict) -> str:
    steps = res["steps"]
    lines = [f"## Real heart-phantom data (4 points, 25 Hz assumed; fundamental {res['omega_hz']:.3f} Hz)", "",
             "Displacement along the normal of the plane through the points (the only component the membrane "
             f"model predicts), scored over samples {res['score_from']}-749; the points' standard deviation there: "
             + ", ".join(f"{s:.2f}" for s in res["deflection_std_mm"]) + " mm.", "",
             "### (a) Prediction of each point, all four measured: MAE / RMSE (mm)", "",
             "| method | " + " | ".join(f"{s} ahead" for s in steps) + " |",
             "| --- | " + " | ".join("---:" for _ in steps) + " |"]
    for name, sc in res["prediction"].items():
        lines.append(f"| {name} | " + " | ".join(
            "n/a" if c["mae"] is None else f"{c['mae']:.3f} / {c['rmse']:.3f}" for c in sc) + " |")
    lines += ["", "### (b) The POI reconstructed from the three others (POI held out): MAE / RMSE (mm)", "",
              "| method | now | " + " | ".join(f"{s} ahead" for s in steps) + " |",
              "| --- | ---: | " + " | ".join("---:" for _ in steps) + " |"]
    for name, sc in res["reconstruction"].items():
        lines.append(f"| {name} | " + " | ".join(
            "n/a" if c["mae"] is None else f"{c['mae']:.3f} / {c['rmse']:.3f}" for c in sc) + " |")
    lines += ["", f"Model parameters chosen on samples < {res['score_from']}: (a) "
              + ", ".join(f"{k}={v:.4g}" for k, v in res["prediction_params"].items()) + "; (b) "
              + ", ".join(f"{k}={v:.4g}" for k, v in res["reconstruction_params"].items()) + ".", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    src = Path(sys.argv[1]) if len(sys.argv) > 1 else HEART
    if not src.is_file():
        sys.exit(f"heart-phantom data absent at {src}")
    print(format_heart_report(evaluate_heart_phantom(src)))
