"""Real hearts in 3-D: the point model against per-point statistics (issue 21).

    python benchmarks/heart_3d.py [--data DIR] [--quick]

Protocol (ST-LSTM's, Zhang et al., IEEE SPL 2022): the model is fitted on the frames before
``train``, runs online over every frame, and is scored on ``score`` at the three measured
points (markers 1-3; the point of interest, marker 0, is not measured), 1, 10, 20 and 40
samples ahead. RMSE of the 3-D Euclidean error, and of the deflection along the normal of
the plane through the points' training-span mean positions (every method projected on the
same normal).

- heart phantom: fit on 0-599, score 600-749 (the source's split);
- in vivo, training span only: fit on 0-449, score 450-599 (samples 600-749 are held out
  and score the project elsewhere; they are not in this data).

Baselines, per point and per coordinate, fitted on the training span only: last value,
training mean, AR(20) by least squares iterated to the horizon, a fixed Fourier series of 5
harmonics of the training span's fundamental (refined by least squares). The point of
interest "now" (its posterior from the three others, not measured itself) is compared with a
linear regression of its coordinates on the other three's, fitted on the training span.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import minimize_scalar

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.points import run_point_tracks  # noqa: E402
from estimator.points.fit import fit_points  # noqa: E402
from formats import load_tracks  # noqa: E402

STEPS = (1, 10, 20, 40)
MEAS = (1, 2, 3)
SETS = {"phantom": ("heart-phantom", 600, 750), "in vivo (training span)": ("heart-invivo-train", 450, 600)}


def _data_dir(arg):
    for d in ([Path(arg)] if arg else []) + [ROOT.parent / "shared" / "data", ROOT / "tests" / "data"]:
        if d.is_dir():
            return d
    raise SystemExit("no data folder: give --data (the shared data, or tests/data)")


def _ar_predict(S, tr, end, h, p=20):
    out = np.zeros((end - tr, S.shape[1]))
    for j in range(S.shape[1]):
        y = S[:tr, j]
        A = np.column_stack([y[p - i - 1:tr - i - 1] for i in range(p)] + [np.ones(tr - p)])
        c, *_ = np.linalg.lstsq(A, y[p:], rcond=None)
        for i, k in enumerate(range(tr, end)):
            hist = list(S[k - h - p + 1:k - h + 1, j])
            for _ in range(h):
                hist.append(float(np.dot(c[:p], hist[::-1][:p]) + c[p]))
            out[i, j] = hist[-1]
    return out


def _fourier(t, S, tr, end, n=5):
    def design(tt, f):
        return np.column_stack([np.ones_like(tt)] + [g(2 * np.pi * f * k * tt) for k in range(1, n + 1)
                                                     for g in (np.cos, np.sin)])
    y = S[:tr] - S[:tr].mean(0)
    fr = np.fft.rfftfreq(8 * tr, t[1] - t[0])
    sp = (np.abs(np.fft.rfft(y, 8 * tr, axis=0)) ** 2).sum(1)
    band = (fr > 0.6) & (fr < 3.5)
    f0 = fr[band][np.argmax(sp[band])]

    def cost(f):
        A = design(t[:tr], f)
        c, *_ = np.linalg.lstsq(A, S[:tr], rcond=None)
        return float(((A @ c - S[:tr]) ** 2).sum())
    f0 = minimize_scalar(cost, bounds=(0.97 * f0, 1.03 * f0), method="bounded").x
    A = design(t[:tr], f0)
    c, *_ = np.linalg.lstsq(A, S[:tr], rcond=None)
    return design(t[tr:end], f0) @ c


def baselines(t, X, tr, end):
    """{name: {h: (end - tr, M, 3) predictions}} of the four per-point baselines."""
    F, M = X.shape[:2]
    S = X.reshape(F, -1)
    four = _fourier(t, S, tr, end).reshape(-1, M, 3)
    mean = S[:tr].mean(0).reshape(M, 3)
    out = {"last value": {}, "training mean": {}, "AR(20)": {}, "Fourier (5)": {}}
    for h in STEPS:
        out["last value"][h] = X[tr - h:end - h]
        out["training mean"][h] = np.broadcast_to(mean, (end - tr, M, 3))
        out["AR(20)"][h] = _ar_predict(S, tr, end, h).reshape(-1, M, 3)
        out["Fourier (5)"][h] = four
    return out


def _rmse(P, X, n, cols):
    e = P[:, cols] - X[:, cols]
    return float(np.sqrt((e ** 2).sum(-1).mean())), float(np.sqrt(((e @ n) ** 2).mean()))


def evaluate_set(name, data_dir, log=print):
    folder, tr, end = SETS[name]
    tracks = load_tracks(data_dir / folder / "tracks.npz")
    t, X = tracks.t, tracks.position_mm
    c = X[:tr].mean(0)
    n = np.linalg.svd(c - c.mean(0))[2][2]
    t0 = time.perf_counter()
    fit = fit_points(t, X, MEAS, train_until_s=float(t[tr]) - 1e-9, objective="ahead",
                     fit_horizons_s=(round(float(t[1] - t[0]), 9), 0.4), log=lambda m: None)
    fit_s = time.perf_counter() - t0
    horizons = [round(h * float(t[1] - t[0]), 9) for h in STEPS]
    results, run = run_point_tracks(tracks, fit.model, horizons_s=horizons, log=lambda m: None)
    Xs = X[tr:end]
    rows = []
    base = baselines(t, X, tr, end)
    cols = list(MEAS)
    for i, h in enumerate(STEPS):
        model = _rmse(run.ahead_mm[i, tr:end], Xs, n, cols)
        b = {k: _rmse(v[h], Xs, n, cols) for k, v in base.items()}
        best3 = min(b, key=lambda k: b[k][0])
        bestn = min(b, key=lambda k: b[k][1])
        rows.append((h, model, best3, b[best3][0], bestn, b[bestn][1], b))
    # the point of interest now, from the other three
    A = np.column_stack([X[:tr, 1:].reshape(tr, -1), np.ones(tr)])
    coef, *_ = np.linalg.lstsq(A, X[:tr, 0], rcond=None)
    reg = np.column_stack([Xs[:, 1:].reshape(end - tr, -1), np.ones(end - tr)]) @ coef
    poi_model = float(np.sqrt(((run.posterior_mm[tr:end, 0] - Xs[:, 0]) ** 2).sum(-1).mean()))
    poi_reg = float(np.sqrt(((reg - Xs[:, 0]) ** 2).sum(-1).mean()))
    return dict(name=name, rows=rows, poi=(poi_model, poi_reg), fit=fit, fit_s=fit_s, train=tr, end=end)


def format_report(res) -> str:
    out = []
    for r in res:
        tr, end = r["train"], r["end"]
        m = r["fit"].model
        out.append(f"### {r['name']}: fitted on samples 0-{tr - 1}, scored on {tr}-{end - 1} "
                   f"(markers {list(MEAS)} measured)\n")
        out.append(f"Point model: {m.n_components} components, orders {m.info['orders']}, fit {r['fit_s']:.1f} s "
                   f"({r['fit'].evaluations} evaluations, objective {r['fit'].objective!r}).\n")
        out.append("| samples ahead | model 3-D | best baseline 3-D | ratio | model normal | best baseline normal | ratio |")
        out.append("| ---: | ---: | --- | ---: | ---: | --- | ---: |")
        for h, model, b3, v3, bn, vn, _ in r["rows"]:
            out.append(f"| {h} | {model[0]:.3f} | {b3} {v3:.3f} | {model[0] / v3:.2f} | {model[1]:.3f} | {bn} {vn:.3f} "
                       f"| {model[1] / vn:.2f} |")
        out.append("")
        out.append("All baselines (3-D / normal RMSE, mm):\n")
        out.append("| samples ahead | " + " | ".join(r["rows"][0][6]) + " |")
        out.append("| ---: |" + " ---: |" * len(r["rows"][0][6]))
        for h, *_, b in r["rows"]:
            out.append(f"| {h} | " + " | ".join(f"{v[0]:.3f} / {v[1]:.3f}" for v in b.values()) + " |")
        out.append("")
        pm, pr = r["poi"]
        out.append(f"Point of interest now from the other three (3-D RMSE): model {pm:.3f} mm, linear regression "
                   f"{pr:.3f} mm (ratio {pm / pr:.2f}).\n")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="folder holding heart-phantom/ and heart-invivo-train/")
    args = ap.parse_args(argv)
    d = _data_dir(args.data)
    res = [evaluate_set(name, d) for name in SETS if (d / SETS[name][0] / "tracks.npz").is_file()]
    print(format_report(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
