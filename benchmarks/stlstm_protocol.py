"""Real hearts against the published ST-LSTM, on its own protocol.

    python benchmarks/stlstm_protocol.py                      # the two emulations below
    python benchmarks/stlstm_protocol.py TRACKS.npz --split 600 [--point 3] [--origins 50]

The protocol of Zhang et al., "Motion Prediction of Beating Heart Using Spatio-Temporal LSTM", IEEE
Signal Processing Letters 29 (2022), repository zwr-04/ST-LSTM (MIT): forecasts of a point of interest
(POI) from origins ``o = split .. split + origins - 1`` (the last sample known) to ``o + h``, h = 1 ..
100 steps; the RMSE at step h over the origins, as 3-D Euclidean error. And the POI "now" from the
other points (the RMSE of its estimate over the frames after the split, the POI never measured).

Each model is fitted on the samples before the split only, as ``membrane fit TRACKS --train-until``
does (:func:`estimator.points.fit.fit_points`), and run over the whole tracks as ``membrane run
--params`` does: causal, a prediction made at frame k from data up to k. Beside it: the last value,
and a ridge regression of the POI's displacement on all points' last 30 samples, one per step,
its regularisation chosen on the last 30 % of the training span (numpy only: what a reader can
check by hand).

The emulations (the in-vivo test span 600-749 is held out from this project):
- in vivo, its training span (``tests/data/heart-invivo-train``): fit on 0-449, origins 450-499;
- the phantom (``tests/data/heart-phantom``): fit on 0-599, origins 600-649: the published protocol.

The published figures are the best of their four temporal LSTMs at each step, and their ST-LSTM's
POI "now", read off their RMSE figures to about +-0.01 mm; their in-vivo ones are of the test span
600-749, not of the in-vivo emulation, and are printed beside it as the bar, not as a like-for-like
comparison.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from estimator.points.fit import fit_points
from estimator.points.run import run_points
from formats import load_tracks

ROOT = Path(__file__).resolve().parents[1]
STEPS = (1, 10, 20, 40, 100)
#: The best published temporal LSTM at each step of STEPS, and the ST-LSTM's POI "now" (mm).
PUBLISHED = {"invivo": ((0.32, 0.53, 0.77, 0.85, 1.04), 0.26), "phantom": ((0.065, 0.068, 0.067, 0.072, 0.077), 0.060)}
EMULATIONS = {"invivo": (ROOT / "tests/data/heart-invivo-train/tracks.npz", 450),
              "phantom": (ROOT / "tests/data/heart-phantom/tracks.npz", 600)}


def forecast_rmse(pred, pos, poi, origins, steps) -> np.ndarray:
    """RMSE (len(steps),) of ``pred(step, origins) -> (len(origins), 3)`` against the POI's positions."""
    return np.array([np.sqrt(np.mean(np.sum((pred(h, origins) - pos[origins + h, poi]) ** 2, axis=-1)))
                     for h in steps])


def ridge_baseline(pos, split, poi, lags=30):
    """The ridge regression of the POI's displacement at each step on all points' last ``lags``
    samples (relative to the POI now), regularisation chosen on the last 30 % of the span."""
    F = pos.shape[0]
    X = pos.reshape(F, -1)

    def feats(k):
        return np.hstack([X[k[:, None] - np.arange(lags)[None, :]].reshape(k.size, -1) - np.tile(pos[k, poi], lags *
                          pos.shape[1]).reshape(k.size, -1), np.ones((k.size, 1))])

    models = {}

    def fit(h, ks, lam):
        Z, Y = feats(ks), pos[ks + h, poi] - pos[ks, poi]
        sd = Z.std(0) + 1e-9
        sd[-1] = 1.0
        R = lam * np.eye(Z.shape[1])
        R[-1, -1] = 1e-9
        return np.linalg.solve((Z / sd).T @ (Z / sd) + R, (Z / sd).T @ Y) / sd[:, None]

    def pred(h, origins):
        if h not in models:
            cut = int(lags + 0.7 * (split - lags))
            tr, va = np.arange(lags, cut - h), np.arange(cut, split - h)
            lam = min((1.0, 10.0, 100.0, 1000.0, 1e4),
                      key=lambda v: np.mean((feats(va) @ fit(h, tr, v) - (pos[va + h, poi] - pos[va, poi])) ** 2))
            models[h] = fit(h, np.arange(lags, split - h), lam)
        return pos[origins, poi] + feats(origins) @ models[h]

    return pred


def evaluate(pos, split, poi=3, n_origins=50, steps=STEPS, log=print) -> dict:
    """Every row of the protocol's two tables on ``pos`` (F, M, 3) with a split."""
    F, M = pos.shape[:2]
    t = np.arange(F) * 0.04
    origins = np.arange(split, split + n_origins)
    if origins[-1] + max(steps) >= F:
        raise ValueError(f"origins {split}..{origins[-1]} + {max(steps)} steps go beyond the {F} samples")
    rows = {"last value": forecast_rmse(lambda h, o: pos[o, poi], pos, poi, origins, steps),
            "ridge on all points' last 30 samples": forecast_rmse(ridge_baseline(pos, split, poi), pos, poi, origins,
                                                                  steps)}
    timing = {}
    for label, direct in (("point model, the filter alone", False), ("point model with its direct predictions", True)):
        t0 = time.perf_counter()
        fit = fit_points(t, pos, tuple(range(M)), train_until_s=split * 0.04, direct=direct, log=lambda *a: None)
        t1 = time.perf_counter()
        run = run_points(fit.model, t, pos, horizons_s=np.array(steps) * 0.04)
        t2 = time.perf_counter()
        rows[label] = forecast_rmse(lambda h, o, run=run: run.ahead_mm[list(steps).index(h), o + h, poi], pos, poi,
                                    origins, steps)
        timing[label] = (t1 - t0, t2 - t1)
    now = {}
    frames = np.arange(split, min(F, split + 150))
    others = tuple(m for m in range(M) if m != poi)
    for label, direct in (("filter", False), ("with the direct read-out", True)):
        fit = fit_points(t, pos, others, train_until_s=split * 0.04, direct=direct, log=lambda *a: None)
        run = run_points(fit.model, t, pos)
        now[label] = float(np.sqrt(np.mean(np.sum((run.posterior_mm[frames, poi] - pos[frames, poi]) ** 2, axis=-1))))
    # the regression of the POI on the other points' last 10 samples (the issue's reference)
    X = pos[:, list(others)].reshape(F, -1)
    k = np.arange(10, split)
    Z = np.hstack([X[k[:, None] - np.arange(10)[None, :]].reshape(k.size, -1), np.ones((k.size, 1))])
    W = np.linalg.lstsq(Z.T @ Z + 1.0 * np.eye(Z.shape[1]), Z.T @ pos[k, poi], rcond=None)[0]
    Zf = np.hstack([X[frames[:, None] - np.arange(10)[None, :]].reshape(frames.size, -1), np.ones((frames.size, 1))])
    now["regression on the others' last 10 samples"] = float(np.sqrt(np.mean(np.sum((Zf @ W - pos[frames, poi]) ** 2,
                                                                                  axis=-1))))
    return {"forecast": rows, "now": now, "timing": timing, "frames_now": (int(frames[0]), int(frames[-1]))}


def print_tables(name, res, steps=STEPS):
    pub = PUBLISHED.get(name)
    print(f"\n### {name}: forecast of the POI, 3-D RMSE (mm)\n")
    print("| model | " + " | ".join(f"{h} step{'s' * (h > 1)}" for h in steps) + " |")
    print("| --- |" + " ---: |" * len(steps))
    if pub is not None:
        note = "" if name == "phantom" else " (test span 600-749: the bar)"
        print(f"| best published temporal LSTM{note} | " + " | ".join(f"**{v}**" for v in pub[0]) + " |")
    for label, r in res["forecast"].items():
        print(f"| {label} | " + " | ".join(f"{v:.3f}" for v in r) + " |")
    a, b = res["frames_now"]
    print(f"\nThe POI now from the other points (frames {a}-{b}): "
          + "; ".join(f"{k} {v:.3f}" for k, v in res["now"].items())
          + (f"; published ST-LSTM **{pub[1]}**" if pub is not None else "") + " mm")
    for label, (tf, tr) in res["timing"].items():
        print(f"{label}: fit {tf:.1f} s, run {tr:.2f} s")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tracks", nargs="?", type=Path)
    ap.add_argument("--split", type=int)
    ap.add_argument("--point", type=int, default=3, help="the POI's marker index (default 3: rows 10-12 of measures)")
    ap.add_argument("--origins", type=int, default=50)
    args = ap.parse_args(argv)
    if args.tracks is not None:
        if args.split is None:
            ap.error("--split is needed with a tracks file")
        runs = {args.tracks.stem: (args.tracks, args.split)}
    else:
        runs = EMULATIONS
    for name, (path, split) in runs.items():
        pos = load_tracks(path).position_mm
        print_tables(name, evaluate(pos, split, args.point, args.origins))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
