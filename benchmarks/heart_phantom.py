"""Evaluation on the real beating-heart phantom trajectories (``shared/data/heart-phantom``).

    python benchmarks/heart_phantom.py [TRACKS] [--quick]

Four points on a phantom heart, 750 samples, 25 Hz assumed (the source does not say),
already in the tracks format (marker 0 is the point of interest, POI). The membrane model
predicts only the displacement along the normal of the plane fitted through the points'
mean positions, so every method is scored on that component (the lateral motion, which a
heart has and the model does not, is not scored; say so when quoting the numbers).

Protocol of the data's source (Zhang et al., IEEE SPL 2022): online prediction 1, 10, 20
and 40 samples ahead, scored over samples 600-749. Everything the model learns comes from
samples before 600: its order (M, N, N_TP, N_TE and the excitation shapes) chosen by BIC,
then a maximum-likelihood fit of mu, d, sigma_w, sigma_v, sigma_theta, omega and the radius
margin (:mod:`estimator.fit.identify`), with a rest offset per measured point (the phantom has
no rim). It then runs online over all samples.

(a) Prediction of each point, the model measuring all four points; baselines last value,
    mean value, per-point Fourier series and autoregressive predictor.
(b) Reconstruction of the POI from the three others with the membrane model (POI held
    out), against a linear regression of the POI on the three others fitted on samples
    before 600 (a data-driven baseline the model does not get) and their mean.

For comparison, version 0.2's model is scored too: one uniform excitation shape, the
rim at 1.25 times the farthest point, no offsets, the noise and material from a grid
searched on samples 300-599 for the smallest one-step error.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import numpy as np

from app.evaluation.baselines import at_horizons, baseline_predictions
from app.evaluation.metrics import coverage
from app.pipeline import marker_geometry
from estimator import ModelParams, dominant_omega, run_filter
from estimator.fit.identify import fit
from estimator.fit.orders import select_order
from formats import load_tracks

__all__ = ["evaluate_heart_phantom", "format_heart_report", "STEPS", "SCORE_FROM", "HEART"]

HEART = Path(__file__).resolve().parents[2] / "shared" / "data" / "heart-phantom" / "tracks.npz"

STEPS = (1, 10, 20, 40)
SCORE_FROM = 600
FREE = ("mu", "d", "sigma_w", "sigma_v_mm", "sigma_theta", "omega", "radius_margin")


def _scores(pred_hfm: np.ndarray, ref: np.ndarray, columns, rows) -> list[dict]:
    out = []
    for h in range(pred_hfm.shape[0]):
        e = (pred_hfm[h][rows][:, columns] - ref[rows][:, columns]).ravel()
        e = e[np.isfinite(e)]
        out.append({"mae": float(np.abs(e).mean()) if e.size else None,
                    "rmse": float(np.sqrt((e**2).mean())) if e.size else None, "n": int(e.size)})
    return out


def _grid(omega: float, radius: float):
    """Version 0.2's grid (uniform shape, 1.25 rim)."""
    k1 = 2.405 / radius
    for ratio, decay, sw, n_tp, st in itertools.product((1.5, 3.0, 6.0), (2.0, 8.0, 30.0), (0.5, 2.0, 8.0),
                                                        (4, 8), (0.5, 4.0)):
        yield dict(mu=0.08 * (ratio * omega / k1) ** 2, d=0.08 * decay, rho=0.08, sigma_w=sw, n_tp=n_tp,
                   sigma_theta=st)


ORDERS = [dict(M=1, N=0, n_te=1, excitation="uniform"), dict(M=1, N=1, n_te=1, excitation="uniform"),
          dict(M=1, N=1, n_te=3, excitation="modes"), dict(M=2, N=1, n_te=1, excitation="uniform"),
          dict(M=2, N=1, n_te=3, excitation="modes"), dict(M=1, N=0, n_te=1, excitation="modes")]


def _learned(geo, meas, t, u, train_until, omega, quick: bool):
    """Order by BIC, then the fit, all on the training span; returns (model, selection, fit)."""
    base = ModelParams(omega=omega, n_tp=8, sigma_v_mm=0.1, rest_offsets=True, radius_margin=1.25)
    build = lambda m: geo.config(meas, m)  # noqa: E731
    orders = [o for o in ORDERS if o["M"] * (2 * o["N"] + 1) <= len(meas)]
    orders = [{**o, "n_tp": n} for o in orders for n in ((8,) if quick else (5, 8))]
    sel = select_order(base, build, t, u, candidates=orders, train_until=train_until, free=FREE,
                       n_design=6 if quick else 8, max_evaluations=120 if quick else 200)
    res = fit(base.replace(**sel.chosen.changes), build, t, u, free=FREE, train_until=train_until,
              n_design=8 if quick else 16, max_evaluations=200 if quick else 400)
    return res.params, sel, res


def evaluate_heart_phantom(path, *, quick: bool = False) -> dict:
    """All numbers of the heart-phantom evaluation (see the module docstring)."""
    t_start = time.perf_counter()
    tracks = load_tracks(path)
    t = tracks.t
    geo = marker_geometry(tracks)
    u = geo.measured_mm
    dt = float(np.median(np.diff(t)))
    horizons = tuple(s * dt for s in STEPS)
    train = t < t[SCORE_FROM]
    train_until = float(t[SCORE_FROM])
    omega = dominant_omega(t[train], u[train])
    rows = np.arange(t.size) >= SCORE_FROM
    tune_rows = (np.arange(t.size) >= 300) & train
    res: dict = {"omega_hz": omega / (2 * np.pi), "radius_mm": geo.frame.radius_mm, "steps": list(STEPS),
                 "score_from": SCORE_FROM, "dt_s": dt, "deflection_std_mm": u[rows].std(axis=0).tolist()}

    def grid_best(meas, target_cols):
        common = ModelParams(M=1, N=1, omega=omega, n_te=1, sigma_v_mm=0.1)
        scores = []
        for g in _grid(omega, geo.frame.radius_mm):
            try:
                cfg = geo.config(meas, common.replace(**g))
            except ValueError:
                continue
            out = run_filter(cfg, t, u, horizons_s=horizons[:1])
            e = np.abs(out.ahead_mm[0][tune_rows][:, target_cols] - u[tune_rows][:, target_cols])
            scores.append((float(np.nanmean(e)), common.replace(**g)))
        return min(scores, key=lambda s: s[0])[1]

    all4 = np.arange(4)
    # (a) prediction of each point
    a = {}
    model_a, sel_a, fit_a = _learned(geo, tuple(all4), t, u, train_until, omega, quick)
    run = run_filter(geo.config(tuple(all4), model_a), t, u, horizons_s=horizons)
    a["membrane model (fitted)"] = _scores(run.ahead_mm, u, all4, rows)
    old = grid_best(tuple(all4), all4)
    a["membrane model (0.2)"] = _scores(run_filter(geo.config(tuple(all4), old), t, u,
                                                             horizons_s=horizons).ahead_mm, u, all4, rows)
    for name, pred in baseline_predictions(t, u, horizons, omega=omega, fourier_window_periods=4.0,
                                           ar_window=250).items():
        a[name] = _scores(pred, u, all4, rows)
    res["prediction"] = a
    # calibration of the one-sample-ahead sigma against the measurements (their noise added)
    calib = {"(a) the four points, 1 ahead": coverage(run.prior_mm, run.prior_std_mm, u, all4, rows,
                                                       extra_variance=model_a.sigma_v_mm**2)}
    res["prediction_model"] = {"order": sel_a.chosen.changes, "fitted": fit_a.values,
                               "std_errors": fit_a.std_errors, "bic": fit_a.bic, "warnings": fit_a.warnings}
    # (b) the POI from the other three
    others = (1, 2, 3)
    b = {}
    model_b, sel_b, fit_b = _learned(geo, others, t, u, train_until, omega, quick)
    out = run_filter(geo.config(others, model_b), t, u, horizons_s=(0.0,) + horizons)
    b["membrane model (fitted)"] = _scores(out.ahead_mm, u, np.array([0]), rows)
    calib["(b) the POI (held out), 1 ahead"] = coverage(out.prior_mm, out.prior_std_mm, u, np.array([0]), rows,
                                                        extra_variance=model_b.sigma_v_mm**2)
    calib["(b) the measured three, 1 ahead"] = coverage(out.prior_mm, out.prior_std_mm, u, np.array(others), rows,
                                                        extra_variance=model_b.sigma_v_mm**2)
    res["calibration"] = {k: v.to_dict() for k, v in calib.items()}
    old = grid_best(others, np.array([0]))
    b["membrane model (0.2)"] = _scores(run_filter(geo.config(others, old), t, u,
                                                             horizons_s=(0.0,) + horizons).ahead_mm, u,
                                                  np.array([0]), rows)
    A = np.column_stack([u[:, 1:4], np.ones(t.size)])
    ok = train & np.all(np.isfinite(A), axis=1) & np.isfinite(u[:, 0])
    coef = np.linalg.lstsq(A[ok], u[ok, 0], rcond=None)[0]
    for name, sig in (("linear regression on the 3 others (fitted on samples < 600)", A @ coef),
                      ("mean of the 3 others", u[:, 1:4].mean(axis=1))):
        # the reconstruction now, then held for each horizon
        arr = np.concatenate([sig[None, :, None], at_horizons(t, sig[:, None], horizons)], axis=0)
        b[name] = _scores(arr, u[:, :1], np.array([0]), rows)
    res["reconstruction"] = b
    res["reconstruction_model"] = {"order": sel_b.chosen.changes, "fitted": fit_b.values,
                                   "std_errors": fit_b.std_errors, "bic": fit_b.bic, "warnings": fit_b.warnings}
    res["seconds"] = time.perf_counter() - t_start
    return res


def _row(name, sc):
    return f"| {name} | " + " | ".join("n/a" if c["mae"] is None else f"{c['mae']:.3f} / {c['rmse']:.3f}"
                                       for c in sc) + " |"


def format_heart_report(res: dict) -> str:
    steps = res["steps"]
    lines = [f"## Real heart-phantom data (4 points, 25 Hz assumed; fundamental {res['omega_hz']:.3f} Hz)", "",
             "Displacement along the normal of the plane through the points (the only component the membrane "
             f"model predicts), scored over samples {res['score_from']}-749; the points' standard deviation there: "
             + ", ".join(f"{s:.2f}" for s in res["deflection_std_mm"]) + " mm. The model's order is chosen by "
             f"BIC and its parameters fitted by maximum likelihood on samples < {res['score_from']} only.", "",
             "### (a) Prediction of each point, all four measured: MAE / RMSE (mm)", "",
             "| method | " + " | ".join(f"{s} ahead" for s in steps) + " |",
             "| --- | " + " | ".join("---:" for _ in steps) + " |"]
    lines += [_row(name, sc) for name, sc in res["prediction"].items()]
    lines += ["", "### (b) The POI reconstructed from the three others (POI held out): MAE / RMSE (mm)", "",
              "| method | now | " + " | ".join(f"{s} ahead" for s in steps) + " |",
              "| --- | ---: | " + " | ".join("---:" for _ in steps) + " |"]
    lines += [_row(name, sc) for name, sc in res["reconstruction"].items()]
    lines += ["", "### Calibration of the predicted sigma on samples 600-749 (sigma_v added: scored against "
              "measurements)", "", "| prediction | within 1 sigma (target 68 +- 5 %) | within 2 sigma (95 +- 3 %) | n |",
              "| --- | ---: | ---: | ---: |"]
    for name, c in res["calibration"].items():
        lines.append(f"| {name} | {100 * c['within_1sigma']:.1f} % | {100 * c['within_2sigma']:.1f} % | {c['n']} |")
    for key, label in (("prediction_model", "(a)"), ("reconstruction_model", "(b)")):
        m = res[key]
        fitted = ", ".join(f"{k}={v:.4g}" for k, v in m["fitted"].items())
        lines += ["", f"{label} order chosen by BIC: {m['order']}; fitted: {fitted}."]
    lines += ["", f"({res['seconds']:.0f} s)", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("tracks", nargs="?", default=str(HEART))
    ap.add_argument("--quick", action="store_true", help="fewer candidate orders and design points")
    a = ap.parse_args()
    if not Path(a.tracks).is_file():
        sys.exit(f"heart-phantom data absent at {a.tracks}")
    print(format_heart_report(evaluate_heart_phantom(a.tracks, quick=a.quick)))
