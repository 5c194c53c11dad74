"""The report of ``membrane evaluate``: ``report.md``, ``metrics.json`` and three figures.

One function per figure (the paper's Fig. 5 and Fig. 6, and an error map), one for the
markdown, and :func:`write_report` writing them all, each file atomically. matplotlib is
needed (the ``evaluate`` extra).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from formats import Results, strict_json, write_bytes_atomic, write_text_atomic

from .baselines import BASELINE_NAMES
from .metrics import Evaluation

__all__ = ["write_report", "report_markdown", "print_table", "figure_deflection", "figure_error_vs_horizon",
           "figure_error_map", "figure_consistency"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    _plt().close(fig)
    return buf.getvalue()


def figure_deflection(results: Results, ev: Evaluation) -> bytes:
    """Fig. 5: measured, true and predicted deflection at a (held-out) point, PNG."""
    plt = _plt()
    t, m = results.t, ev.point
    fig, ax = plt.subplots(figsize=(9, 3.6))
    ax.plot(t, results.measured_mm[:, m], ".", ms=2.5, color="0.5", label="measured")
    if ev.reference == "truth":
        ax.plot(t, ev.reference_mm[:, m], "-", lw=1.0, color="k", label="true")
    ax.plot(t, results.prior_mm[:, m], "-", lw=1.0, color="C3", label="predicted (one frame ahead)")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("deflection [mm]")
    xy = results.marker_xy_mm[m] / results.frame.radius_mm
    ax.set_title(f"marker {m} at (x, y)/a = ({xy[0]:.2f}, {xy[1]:.2f}), "
                 f"{'held out' if not results.is_measurement[m] else 'measurement point'}")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return _png(fig)


def figure_error_vs_horizon(ev: Evaluation) -> bytes:
    """Fig. 6: mean error against the prediction horizon for every method, PNG."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for name, per_h in ev.methods.items():
        per_point = name in BASELINE_NAMES
        ys = [(s.measurement if per_point else s.held_out) for s in per_h]
        ys = [np.nan if s is None or s.mean is None else s.mean for s in ys]
        if np.all(np.isnan(ys)):
            continue
        ax.plot(ev.horizons_s, ys, "o-", ms=3, label=f"{name} ({'measurement' if per_point else 'held-out'} pts)")
    ax.set_xlabel("prediction horizon [s]")
    ax.set_ylabel("mean |error| [mm]")
    if ax.get_lines():
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no method has an error at these horizons", ha="center", va="center", transform=ax.transAxes)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _png(fig)


def figure_error_map(results: Results, ev: Evaluation) -> bytes:
    """Mean error one frame ahead of every marker, over the membrane, PNG."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 4.6))
    a = results.frame.radius_mm
    ax.add_patch(plt.Circle((0, 0), a, fill=False, color="k"))
    e = ev.per_marker_mean_error
    vmax = float(np.nanmax(e)) if np.isfinite(e).any() else 1.0
    sc = None
    for sel, marker, lab in ((results.is_measurement, "o", "measurement"), (~results.is_measurement, "^", "held out")):
        if sel.any():
            sc = ax.scatter(*results.marker_xy_mm[sel].T, c=e[sel], marker=marker, cmap="viridis", vmin=0,
                            vmax=vmax, s=60, edgecolors="k", label=lab)
    if sc is not None:
        fig.colorbar(sc, ax=ax, label="mean |error| one frame ahead [mm]")
    ax.set_aspect("equal")
    ax.set_xlim(-1.05 * a, 1.05 * a)
    ax.set_ylim(-1.05 * a, 1.05 * a)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return _png(fig)


def figure_consistency(results: Results, ev: Evaluation) -> bytes:
    """NIS per degree of freedom and held-out NEES per marker over time (1 when consistent),
    each with a one-second running mean, and the 95 % band of the NIS."""
    plt = _plt()
    c, t = ev.consistency, results.t
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    w = max(1, int(round(1.0 / dt)))

    def running(v):
        ok = np.isfinite(v)
        num = np.convolve(np.where(ok, v, 0.0), np.ones(w), "same")
        den = np.convolve(ok.astype(float), np.ones(w), "same")
        with np.errstate(invalid="ignore", divide="ignore"):
            return num / den

    ax = axes[0]
    ax.plot(t, c.nis, ".", ms=1.5, color="0.6", label="NIS / m per frame")
    ax.plot(t, running(c.nis), color="C0", label="1 s running mean")
    ax.fill_between(t, c.nis_band[:, 0], c.nis_band[:, 1], color="C0", alpha=0.12, label="95 % band of chi2(m)/m")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_ylabel("NIS / m")
    ax.set_yscale("log")
    ax.legend(fontsize=7, loc="upper right")
    ax = axes[1]
    ax.plot(t, c.nees, ".", ms=1.5, color="0.6", label="held-out NEES per marker")
    ax.plot(t, running(c.nees), color="C1", label="1 s running mean")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_yscale("log")
    ax.set_ylabel("NEES / marker")
    ax.set_xlabel("t [s]")
    ax.legend(fontsize=7, loc="upper right")
    for a in axes:
        a.axvspan(t[0], t[0] + ev.skip_s, color="0.9", zorder=-1)
    fig.tight_layout()
    return _png(fig)


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.1f} %"


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def report_markdown(ev: Evaluation, *, title: str = "Evaluation") -> str:
    """The text of ``report.md``."""
    p = ev.paper_table
    lines = [f"# {title}", "",
             f"Scored against the **{ev.reference}** deflection over {ev.frames_scored} of {ev.frames} frames (the "
             f"first {ev.skip_s:g} s are the filter's start-up). {ev.measurement} measurement (collocation) markers, "
             f"{ev.held_out} held out; on average **{ev.available_per_frame:.1f} of {ev.measurement}** measurements "
             "available per frame.", "",
             "## Prediction error by method and horizon (mm)", "",
             "Per-point methods need the point's own past measurements, so at held-out points they have "
             "nothing (n/a); the membrane model predicts there from the other points.", "",
             "| method | horizon [s] | held-out mean | held-out max | held-out RMS | measurement mean | measurement max |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, per_h in ev.methods.items():
        for h, s in zip(ev.horizons_s, per_h):
            ho = s.held_out
            lines.append(f"| {name} | {h:.3f} | {_fmt(ho and ho.mean)} | {_fmt(ho and ho.max)} | {_fmt(ho and ho.rms)} | "
                         f"{_fmt(s.measurement.mean)} | {_fmt(s.measurement.max)} |")
    lines += ["", "## The paper's numbers (Section V) beside this run", "",
              "| | paper | this run |", "| --- | ---: | ---: |",
              f"| mean prediction error at non-collocation points, one frame ahead (mm) | 1.39 | "
              f"{_fmt(p['prior_held_out'].mean)} |",
              f"| maximum (mm) | 6.8 | {_fmt(p['prior_held_out'].max)} |",
              f"| RMS (mm) | - | {_fmt(p['prior_held_out'].rms)} |",
              f"| same at measurement points, mean / max (mm) | - | {_fmt(p['prior_measurement'].mean)} / "
              f"{_fmt(p['prior_measurement'].max)} |",
              f"| measurement points available per frame | 15 of 30 | {ev.available_per_frame:.1f} of "
              f"{ev.measurement} |", ""]
    r = ev.reconstruction
    lines += ["## Reconstruction now (horizon 0): filtered and smoothed (mm)", "",
              "The filtered estimate of frame k uses frames up to k; the RTS smoother uses all frames (the best "
              "reconstruction of occluded points when the whole recording is available).", "",
              "| estimate | held-out mean | held-out max | held-out RMS | measurement mean |",
              "| --- | ---: | ---: | ---: | ---: |"]
    for name in ("filtered", "smoothed"):
        if f"{name}_held_out" in r:
            ho, me = r[f"{name}_held_out"], r[f"{name}_measurement"]
            lines.append(f"| {name} | {_fmt(ho.mean)} | {_fmt(ho.max)} | {_fmt(ho.rms)} | {_fmt(me.mean)} |")
    if "smoothed_held_out" not in r:
        lines.append("| smoothed | (not in the results file) | | | |")
    if ev.positions:
        lines += ["", "## 3-D position error (mm)", "",
                  f"Euclidean distance to the {ev.position_reference} 3-D positions (the spec's position_prior_mm and "
                  f"position_ahead_mm); 'locked': only the {ev.frames_locked} scored frames where the estimator had "
                  "its frequencies (the others' predictions are placeholders).", "",
                  "| prediction | held-out mean | held-out max | held-out RMS | measurement mean | measurement RMS | "
                  "held-out mean, locked | measurement mean, locked |",
                  "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
        for name, d in ev.positions.items():
            ho, me = d["held_out"], d["measurement"]
            lines.append(f"| {name} | {_fmt(ho.mean)} | {_fmt(ho.max)} | {_fmt(ho.rms)} | {_fmt(me.mean)} | "
                         f"{_fmt(me.rms)} | {_fmt(d['held_out_locked'].mean)} | {_fmt(d['measurement_locked'].mean)} |")
    cons = ev.consistency.summary(ev.rows)
    lines += ["", "## Calibration of the predicted standard deviations", "",
              "Share of errors within one and two predicted standard deviations (calibrated: 68.3 % and 95.4 %)"
              + ("; against measurements the measurement noise is added to the variance" if ev.reference == "measured"
                 else "") + ".", "",
              "| prediction | within 1 sigma | within 2 sigma | values |", "| --- | ---: | ---: | ---: |"]
    for name, cv in ev.calibration.items():
        lines.append(f"| {name.replace('_', ' ')} | {_pct(cv.within_1sigma)} | {_pct(cv.within_2sigma)} | {cv.n} |")
    if ev.intervals:
        lines += ["", "## Calibrated intervals (online conformal calibration)", "",
                  "Share of the held-out markers' errors within the results' calibrated half-widths (`*_q68_mm`, "
                  "`*_q95_mm`: adaptive conformal inference on the run's own measured markers; for 3-D, balls of those "
                  "radii). Target 63-73 % and 92-98 %.", "",
                  "| prediction | within q68 | within q95 | values |", "| --- | ---: | ---: | ---: |"]
        for name, cv in ev.intervals.items():
            lines.append(f"| {name.replace('_', ' ')} | {_pct(cv.within_1sigma)} | {_pct(cv.within_2sigma)} | {cv.n} |")
    lines += ["", f"NIS per degree of freedom: mean {_fmt(cons['mean_nis_per_dof'])} (consistent: 1), "
              f"{_pct(cons['nis_within_95'])} of frames inside the 95 % band; held-out NEES per marker: mean "
              f"{_fmt(cons['mean_nees_per_marker'])} (consistent: 1).", "",
              "## Figures", "", "![deflection](deflection.png)", "", "![error vs horizon](error_vs_horizon.png)", "",
              "![error map](error_map.png)", "", "![consistency](consistency.png)", ""]
    return "\n".join(lines)


def write_report(results: Results, ev: Evaluation, report_dir, *, title: str = "Evaluation") -> Path:
    """``report.md``, ``metrics.json`` and figures in ``report_dir``; returns the report path."""
    out = Path(report_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures = {"deflection.png": figure_deflection(results, ev), "error_vs_horizon.png": figure_error_vs_horizon(ev),
               "error_map.png": figure_error_map(results, ev), "consistency.png": figure_consistency(results, ev)}
    text = report_markdown(ev, title=title)
    write_text_atomic(out / "metrics.json", strict_json(ev.to_json(), indent=2))
    for name, png in figures.items():
        write_bytes_atomic(out / name, png)
    return write_text_atomic(out / "report.md", text)


def print_table(ev: Evaluation) -> None:
    """The table of errors by method and horizon, and the paper's numbers, on stdout."""
    print(f"{'method':24s} {'horizon':>8s} {'held-out mean':>14s} {'max':>7s} {'meas. mean':>11s} {'max':>7s}")
    for name, per_h in ev.methods.items():
        for h, s in zip(ev.horizons_s, per_h):
            ho = s.held_out
            print(f"{name:24s} {h:8.3f} {_fmt(ho and ho.mean):>14s} {_fmt(ho and ho.max):>7s} "
                  f"{_fmt(s.measurement.mean):>11s} {_fmt(s.measurement.max):>7s}")
    p = ev.paper_table["prior_held_out"]
    print(f"paper: mean 1.39 mm, max 6.8 mm at non-collocation points; this run: mean {_fmt(p.mean)} mm, max "
          f"{_fmt(p.max)} mm; {ev.available_per_frame:.1f} of {ev.measurement} measurements per frame")
