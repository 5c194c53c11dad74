"""A sweep's tables (CSV, Parquet) and its report (:func:`write_tables`, :func:`write_sweep_report`)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from formats import write_bytes_atomic, write_text_atomic

from .spec import SweepSpec


def write_tables(rows: list[dict], out_dir) -> tuple[Path, Path | None]:
    """``results.csv`` always and ``results.parquet`` when pyarrow is installed (typed,
    compressed, columnar: what large sweeps are analysed from); returns their paths."""

    out = Path(out_dir)
    cols = list(dict.fromkeys(k for r in rows for k in r if k != "counted"))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols})
    csv_path = write_text_atomic(out / "results.csv", buf.getvalue())
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return csv_path, None
    table = pa.Table.from_pylist([{k: r.get(k) for k in cols} for r in rows])
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return csv_path, write_bytes_atomic(out / "results.parquet", sink.getvalue().to_pybytes())


def write_sweep_report(rows: list[dict], spec: SweepSpec, out_dir) -> Path:
    """``report.md``: the best setting per input and per group (the input's folder), a ranking
    of the settings by their mean rank over the inputs, and one sensitivity figure per swept
    parameter (the error against it: mean over everything else, and the range)."""

    out = Path(out_dir)
    if spec.task == "fit":
        lines = [f"# Fits of {spec.path.name}", "", f"{len(rows)} fits.", "",
                 "See results.csv / results.parquet: one row of fitted parameters per input and setting.", ""]
        return write_text_atomic(out / "report.md", "\n".join(lines))
    metric = f"held_out_mean_{spec.horizons_s[0]:g}"
    if all(r.get(metric) is None for r in rows):
        metric = f"measurement_mean_{spec.horizons_s[0]:g}"
    params = [k for k in dict.fromkeys(k for r in rows for k in r if k.startswith("param_"))]

    def label(r):
        return ", ".join(f"{k[6:]}={r.get(k)}" for k in params) or "(defaults)"

    lines = [f"# Sweep {spec.path.name}", "",
             f"{len(rows)} tasks: {len(spec.inputs)} inputs x {len(spec.settings)} settings; scored by `{metric}` "
             f"(mm; lower is better), the first {spec.skip_s:g} s not scored.", "",
             "## Best setting per input", "", "| input | best setting | error | worst | runtime (s) |",
             "| --- | --- | ---: | ---: | ---: |"]
    by_input: dict[str, list] = {}
    for r in rows:
        by_input.setdefault(r["path"], []).append(r)
    ranks: dict[str, list] = {}
    for p, rs in by_input.items():
        ok = [r for r in rs if r.get(metric) is not None]
        if not ok:
            continue
        ok.sort(key=lambda r: r[metric])
        lines.append(f"| {Path(p).name} | {label(ok[0])} | {ok[0][metric]:.4f} | {ok[-1][metric]:.4f} | "
                     f"{np.nanmean([r.get('runtime_s', np.nan) for r in ok]):.2f} |")
        for i, r in enumerate(ok):
            ranks.setdefault(label(r), []).append(i + 1)
    groups: dict[str, dict] = {}
    for r in rows:
        if r.get(metric) is not None:
            groups.setdefault(str(Path(r["path"]).parent.name), {}).setdefault(label(r), []).append(r[metric])
    lines += ["", "## Best setting per group (the inputs' folder)", "", "| group | inputs | best setting | mean error |",
              "| --- | ---: | --- | ---: |"]
    for g, by_label in groups.items():
        best = min(by_label.items(), key=lambda kv: np.mean(kv[1]))
        lines.append(f"| {g} | {max(len(v) for v in by_label.values())} | {best[0]} | {np.mean(best[1]):.4f} |")
    lines += ["", "## Ranking of the settings (mean rank over the inputs; 1 is best)", "",
              "| rank | setting | mean rank | mean error |", "| ---: | --- | ---: | ---: |"]
    mean_err = {}
    for r in rows:
        if r.get(metric) is not None:
            mean_err.setdefault(label(r), []).append(r[metric])
    for i, (lab, rk) in enumerate(sorted(ranks.items(), key=lambda kv: np.mean(kv[1]))):
        lines.append(f"| {i + 1} | {lab} | {np.mean(rk):.2f} | {np.mean(mean_err[lab]):.4f} |")
    bad = [r for r in rows if r.get("error")]
    if bad:
        lines += ["", f"## Failed tasks ({len(bad)})", "", "| input | setting | error |", "| --- | --- | --- |"]
        lines += [f"| {r['input']} | {label(r)} | {str(r['error']).replace('|', '/')} |" for r in bad]
    figures = _sensitivity_figures([r for r in rows if not r.get("error")], params, metric)
    if figures:
        lines += ["", "## Sensitivity", ""]
        for name, png in figures.items():
            write_bytes_atomic(out / name, png)
            lines += [f"![{name}]({name})", ""]
    return write_text_atomic(out / "report.md", "\n".join(lines) + "\n")


def _sensitivity_figures(rows, params, metric) -> dict[str, bytes]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = {}
    for p in params:
        vals = {}
        for r in rows:
            if r.get(metric) is not None and r.get(p) is not None:
                vals.setdefault(r[p], []).append(r[metric])
        if len(vals) < 2:
            continue
        keys = list(vals)
        numeric = all(isinstance(k, (int, float)) and not isinstance(k, bool) for k in keys)
        keys = sorted(keys) if numeric else keys
        x = keys if numeric else list(range(len(keys)))
        mean = [np.mean(vals[k]) for k in keys]
        lo, hi = [np.min(vals[k]) for k in keys], [np.max(vals[k]) for k in keys]
        fig, ax = plt.subplots(figsize=(5, 3.2))
        ax.fill_between(x, lo, hi, alpha=0.2, label="range over the rest")
        ax.plot(x, mean, "o-", label="mean")
        if not numeric:
            ax.set_xticks(x, [str(k) for k in keys])
        ax.set_xlabel(p[6:])
        ax.set_ylabel(f"{metric} [mm]")
        ax.legend(fontsize=7)
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=100)
        plt.close(fig)
        figs[f"sensitivity_{p[6:]}.png"] = buf.getvalue()
    return figs

