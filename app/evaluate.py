"""``membrane evaluate``: the paper's results table and figures, against baselines.

For a results file (and, when known, the truth) it computes, per method and prediction
horizon, the mean, maximum and RMS error at the held-out markers (the paper's
non-collocation points) and at the measurement markers, and the average number of
measurements available per frame (the paper: 15 of 30). The estimator is re-run over the
same measured deflections with both excitation methods, and the per-point baselines of
:mod:`app.baselines` run on the same data; per-point methods have no data at held-out
markers, which the table says (that is the paper's point).

Errors are taken against the true deflection where a truth file exists (the truth's marker
positions expressed in the run's membrane frame), else against the measured deflection.
Frames before ``skip_s`` (the filter's start-up) are not scored.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from vision.formats import Results

from .baselines import BASELINES
from .pipeline import make_config, run_estimator

__all__ = ["error_stats", "reference_deflection", "method_predictions", "evaluate", "write_report",
           "DEFAULT_HORIZONS"]

DEFAULT_HORIZONS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5)  # and one frame period first


def error_stats(pred: np.ndarray, ref: np.ndarray, columns: np.ndarray, rows: np.ndarray) -> dict:
    """Mean, max and RMS of ``|pred - ref|`` over the selected frames and markers (NaN-aware)."""
    if not columns.any():
        return {"mean": None, "max": None, "rms": None, "n": 0}
    e = np.abs(pred[rows][:, columns] - ref[rows][:, columns])
    e = e[np.isfinite(e)]
    if e.size == 0:
        return {"mean": None, "max": None, "rms": None, "n": 0}
    return {"mean": float(e.mean()), "max": float(e.max()), "rms": float(np.sqrt((e**2).mean())), "n": int(e.size)}


def reference_deflection(results: Results, truth=None, *, tol_mm: float = 3.0):
    """The deflection to score against, (F, M), and its name ('truth' or 'measured')."""
    if truth is None:
        return results.measured_mm, "measured"
    from vision.accuracy import match_markers_to_truth

    ids = match_markers_to_truth(results.frame, results.marker_xy_mm, truth, tol_mm=tol_mm)
    if truth.t.shape != results.t.shape or not np.allclose(truth.t, results.t):
        raise ValueError("the truth's frame times differ from the results' (is it the same recording?)")
    ref = np.full(results.measured_mm.shape, np.nan)
    ok = ids >= 0
    ref[:, ok] = results.frame.to_membrane(truth.position_mm[:, ids[ok]])[1]
    return ref, "truth"


def _config_from(results: Results):
    if "config_json" not in results.extra:
        return None
    cfg = json.loads(str(results.extra["config_json"]))
    drop = {"marker_r_mm", "marker_phi", "measurement", "collocation_r_mm", "collocation_phi", "radius_mm"}
    return {k: v for k, v in cfg.items() if k not in drop}


def method_predictions(results: Results, horizons, *, methods=("augmented", "setpoint"), baselines=True) -> dict:
    """Predictions (H, F, M) of every method at the given horizons, from the results' data."""
    t = results.t
    out: dict[str, np.ndarray] = {}
    params = _config_from(results)
    meas = np.flatnonzero(results.is_measurement)
    if params is not None:
        for method in methods:
            p = {**params, "method": method}
            cfg = make_config(results.marker_xy_mm, results.frame, meas, **p)
            run = run_estimator(cfg, t, results.measured_mm, horizons_s=horizons)
            out[f"estimator ({method})"] = run["ahead_mm"]
    else:  # a foreign results file: only what it holds, at its own horizons
        hs = list(results.horizons_s)
        idx = [hs.index(h) if h in hs else None for h in horizons]
        arr = np.full((len(horizons), *results.prior_mm.shape), np.nan)
        for i, j in enumerate(idx):
            if j is not None:
                arr[i] = results.ahead_mm[j]
        out["results file"] = arr
    if baselines:
        omega = float(params["omega"]) if params is not None else dominant_omega(t, results.measured_mm)
        only_meas = np.where(results.is_measurement[None, :], results.measured_mm, np.nan)
        for name, fn in BASELINES.items():
            out[name] = fn(t, only_meas, horizons, omega=omega)
    return out


def dominant_omega(t: np.ndarray, measured: np.ndarray) -> float:
    """The fundamental angular frequency of the mean measured deflection (FFT peak)."""
    x = np.nanmean(measured, axis=1)
    x = np.where(np.isfinite(x), x, np.nanmean(x)) - np.nanmean(x)
    dt = float(np.median(np.diff(t)))
    n = 8 * x.size
    f = np.fft.rfftfreq(n, dt)
    spec = np.abs(np.fft.rfft(x, n))
    spec[f < 0.2] = 0
    return 2 * np.pi * float(f[np.argmax(spec)])


def evaluate(results: Results, truth=None, *, horizons=None, skip_s: float = 3.0, baselines=True,
             point: int | None = None) -> dict:
    """All metrics of a run (see the module docstring); returns a JSON-ready dict.

    ``horizons`` default: one frame period, then 0.05 .. 0.5 s.
    """
    if horizons is None:
        dt = float(np.median(np.diff(results.t))) if results.t.size > 1 else 0.0
        horizons = (dt,) + tuple(h for h in DEFAULT_HORIZONS if h > dt + 1e-9)
    ref, ref_name = reference_deflection(results, truth)
    preds = method_predictions(results, horizons, baselines=baselines)
    rows = results.t >= results.t[0] + skip_s
    if not rows.any():
        raise ValueError(f"the recording is shorter than the {skip_s} s start-up that is not scored")
    held, meas = ~results.is_measurement, results.is_measurement
    used = results.extra.get("used")
    available = (np.isfinite(results.measured_mm[:, meas]).sum(axis=1) if used is None else used[:, meas].sum(axis=1))
    table = {}
    for name, pred in preds.items():
        table[name] = {}
        for h, lead in enumerate(horizons):
            table[name][f"{lead:.4f}"] = {
                "held_out": error_stats(pred[h], ref, held, rows) if name not in BASELINES else None,
                "measurement": error_stats(pred[h], ref, meas, rows),
            }
    # the paper's numbers: one frame ahead (the prior of each frame), at the non-collocation points
    paper = {"prior_held_out": error_stats(results.prior_mm, ref, held, rows),
             "prior_measurement": error_stats(results.prior_mm, ref, meas, rows),
             "posterior_held_out": error_stats(results.posterior_mm, ref, held, rows)}
    per_marker = np.nanmean(np.abs(results.prior_mm - ref)[rows], axis=0)
    if point is None:
        cand = np.flatnonzero(held) if held.any() else np.arange(held.size)
        r = np.hypot(*results.marker_xy_mm[cand].T)
        point = int(cand[np.argmin(np.abs(r - 0.7 * results.frame.radius_mm))])
    return {
        "reference": ref_name, "frames": int(results.t.size), "frames_scored": int(rows.sum()), "skip_s": skip_s,
        "markers": int(held.size), "held_out": int(held.sum()), "measurement": int(meas.sum()),
        "available_per_frame": float(available[rows].mean()), "horizons_s": list(map(float, horizons)),
        "paper_table": paper, "methods": table, "per_marker_mean_error": per_marker.tolist(), "point": point,
        "_preds": preds, "_ref": ref, "_rows": rows,
    }


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def write_report(results: Results, metrics: dict, report_dir, *, title: str = "Evaluation") -> Path:
    """``report.md``, ``metrics.json`` and figures in ``report_dir``; returns the report path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(report_dir)
    out.mkdir(parents=True, exist_ok=True)
    ref = metrics["_ref"]
    horizons = metrics["horizons_s"]
    clean = {k: v for k, v in metrics.items() if not k.startswith("_")}
    (out / "metrics.json").write_text(json.dumps(clean, indent=2))
    t = results.t
    m = metrics["point"]
    # Fig. 5: deflection at a non-collocation point
    fig, ax = plt.subplots(figsize=(9, 3.6))
    ax.plot(t, results.measured_mm[:, m], ".", ms=2.5, color="0.5", label="measured")
    if metrics["reference"] == "truth":
        ax.plot(t, ref[:, m], "-", lw=1.0, color="k", label="true")
    ax.plot(t, results.prior_mm[:, m], "-", lw=1.0, color="C3", label="predicted (one frame ahead)")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("deflection [mm]")
    xy = results.marker_xy_mm[m] / results.frame.radius_mm
    ax.set_title(f"marker {m} at (x, y)/a = ({xy[0]:.2f}, {xy[1]:.2f}), "
                 f"{'held out' if not results.is_measurement[m] else 'measurement point'}")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "deflection.png", dpi=110)
    plt.close(fig)
    # Fig. 6: error against horizon
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for name, per_h in metrics["methods"].items():
        key = "measurement" if name in BASELINES else "held_out"
        ys = [per_h[f"{h:.4f}"][key]["mean"] for h in horizons]
        if all(y is None for y in ys):
            continue
        ax.plot(horizons, [np.nan if y is None else y for y in ys], "o-", ms=3,
                label=f"{name} ({'measurement pts' if key == 'measurement' else 'held-out pts'})")
    ax.set_xlabel("prediction horizon [s]")
    ax.set_ylabel("mean |error| [mm]")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "error_vs_horizon.png", dpi=110)
    plt.close(fig)
    # error over the membrane
    fig, ax = plt.subplots(figsize=(5, 4.6))
    a = results.frame.radius_mm
    ax.add_patch(plt.Circle((0, 0), a, fill=False, color="k"))
    e = np.asarray(metrics["per_marker_mean_error"])
    for sel, marker, lab in ((results.is_measurement, "o", "measurement"), (~results.is_measurement, "^", "held out")):
        sc = ax.scatter(*results.marker_xy_mm[sel].T, c=e[sel], marker=marker, cmap="viridis", vmin=0,
                        vmax=np.nanmax(e), s=60, edgecolors="k", label=lab)
    fig.colorbar(sc, ax=ax, label="mean |error| one frame ahead [mm]")
    ax.set_aspect("equal")
    ax.set_xlim(-1.05 * a, 1.05 * a)
    ax.set_ylim(-1.05 * a, 1.05 * a)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(out / "error_map.png", dpi=110)
    plt.close(fig)
    # report
    p = metrics["paper_table"]
    lines = [f"# {title}", "",
             f"Scored against the **{metrics['reference']}** deflection over {metrics['frames_scored']} of "
             f"{metrics['frames']} frames (the first {metrics['skip_s']:g} s are the filter's start-up). "
             f"{metrics['measurement']} measurement (collocation) markers, {metrics['held_out']} held out; "
             f"on average **{metrics['available_per_frame']:.1f} of {metrics['measurement']}** measurements "
             "available per frame.", "",
             "## Prediction error by method and horizon (mm)", "",
             "Per-point methods need the point's own past measurements, so at held-out points they have "
             "nothing (n/a); the membrane model predicts there from the other points.", "",
             "| method | horizon [s] | held-out mean | held-out max | held-out RMS | measurement mean | measurement max |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, per_h in metrics["methods"].items():
        for h in horizons:
            c = per_h[f"{h:.4f}"]
            ho = c["held_out"] or {"mean": None, "max": None, "rms": None}
            lines.append(f"| {name} | {h:.3f} | {_fmt(ho['mean'])} | {_fmt(ho['max'])} | {_fmt(ho['rms'])} | "
                         f"{_fmt(c['measurement']['mean'])} | {_fmt(c['measurement']['max'])} |")
    lines += ["", "## The paper's numbers (Section V) beside this run", "",
              "| | paper | this run |", "| --- | ---: | ---: |",
              f"| mean prediction error at non-collocation points, one frame ahead (mm) | 1.39 | "
              f"{_fmt(p['prior_held_out']['mean'])} |",
              f"| maximum (mm) | 6.8 | {_fmt(p['prior_held_out']['max'])} |",
              f"| RMS (mm) | - | {_fmt(p['prior_held_out']['rms'])} |",
              f"| same at measurement points, mean / max (mm) | - | {_fmt(p['prior_measurement']['mean'])} / "
              f"{_fmt(p['prior_measurement']['max'])} |",
              f"| measurement points available per frame | 15 of 30 | {metrics['available_per_frame']:.1f} of "
              f"{metrics['measurement']} |", "",
              "## Figures", "", "![deflection](deflection.png)", "", "![error vs horizon](error_vs_horizon.png)", "",
              "![error map](error_map.png)", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def print_table(metrics: dict) -> None:
    print(f"{'method':24s} {'horizon':>8s} {'held-out mean':>14s} {'max':>7s} {'meas. mean':>11s} {'max':>7s}")
    for name, per_h in metrics["methods"].items():
        for h in metrics["horizons_s"]:
            c = per_h[f"{h:.4f}"]
            ho = c["held_out"] or {"mean": None, "max": None}
            print(f"{name:24s} {h:8.3f} {_fmt(ho['mean']):>14s} {_fmt(ho['max']):>7s} "
                  f"{_fmt(c['measurement']['mean']):>11s} {_fmt(c['measurement']['max']):>7s}")
    p = metrics["paper_table"]
    print(f"paper: mean 1.39 mm, max 6.8 mm at non-collocation points; this run: mean "
          f"{_fmt(p['prior_held_out']['mean'])} mm, max {_fmt(p['prior_held_out']['max'])} mm; "
          f"{metrics['available_per_frame']:.1f} of {metrics['measurement']} measurements per frame")
