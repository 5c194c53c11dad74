"""Sweeps: many inputs × many model settings, run (or fitted) on Dask, one table at the end.

``membrane sweep SPEC --out DIR`` reads a TOML spec::

    inputs = ["data/*.npz", "recordings/rig1"]      # tracks files or recording folders, globs
    horizons_s = [0.05, 0.1, 0.2]                    # errors scored at these leads (the default)
    skip_s = 3.0                                     # start-up not scored
    n_measurement = 30                               # measurement markers (optional), seed
    task = "run"                                     # or "fit": one fit per input and setting

    [grid]                                           # every combination
    M = [1, 2, 3]
    method = ["augmented", "setpoint"]
    fitted = [false, true]                           # fitted-or-default: fit, then run

    [random]                                         # and/or n random settings
    n = 8
    sigma_v_mm = { log_uniform = [0.05, 0.5] }
    sigma_w = { uniform = [0.1, 2.0] }
    n_tp = [3, 5, 8]                                 # a list: a random choice

    [fit]                                            # for fitted = true and task = "fit"
    free = ["mu", "d", "sigma_w", "sigma_v_mm"]
    train_until = 12.0
    objective = "innovations"

Each task is one input and one setting: the run over the input (the whole-run compiled path;
a recording goes through the vision stage), scored at the held-out markers and the
measurement markers at each horizon (against the truth when the recording has one, else the
measurements), and one row: the setting, the input's name and checksum, the errors, the
log-likelihood and the runtime.

Workers read the inputs from their paths (a shared filesystem on a cluster); only the path
and the setting travel through the scheduler, and only the row comes back. Every finished
task's row is cached in ``DIR/cache/KEY.json`` (the key: the input's checksum, the setting,
the scoring options and the code version), created exclusively, so a stopped sweep or a
killed worker re-runs only what is missing and no task counts twice.
"""

from __future__ import annotations

import glob
import hashlib
import itertools
import json
import math
import os
import time
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from .pipeline.plan import DEFAULT_HORIZONS_S, DEFAULT_SKIP_S, InputFacts, RunOptions, model_from_options, resolve_plan

__all__ = ["SweepSpec", "read_spec", "sweep_tasks", "run_task", "run_sweep", "code_version", "input_checksum",
           "write_tables", "write_sweep_report", "TASKS"]

TASKS = ("run", "fit")
_SPEC_KEYS = {"inputs", "horizons_s", "skip_s", "n_measurement", "seed", "task", "grid", "random", "fit"}
_FIT_KEYS = {"free", "train_until", "objective", "max_evaluations"}


@dataclass(frozen=True)
class SweepSpec:
    """A parsed, checked sweep spec (see the module docstring)."""

    path: Path
    inputs: tuple[Path, ...]
    settings: tuple[dict, ...]
    horizons_s: tuple[float, ...] = DEFAULT_HORIZONS_S
    skip_s: float = DEFAULT_SKIP_S
    n_measurement: int | None = None
    seed: int = 0
    task: str = "run"
    fit: dict = field(default_factory=dict)


def _model_fields() -> dict:
    from estimator import ModelParams

    return {f.name: f for f in fields(ModelParams)}


#: Tasks a sweep may have unless told otherwise (``--max-tasks``).
MAX_TASKS = 10_000


def _check_types(path, doc: dict) -> None:
    """The spec's scalar keys have the types they must have (TOML's bool is not an integer)."""
    def is_int(v):
        return isinstance(v, int) and not isinstance(v, bool)

    def is_num(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    h = doc.get("horizons_s", [0.05])
    if not isinstance(h, list) or not h or not all(is_num(x) and x >= 0 for x in h):
        raise ValueError(f"{path}: horizons_s must be a non-empty list of leads >= 0 s, e.g. [0.05, 0.1], got {h!r}")
    if "n_measurement" in doc and not (is_int(doc["n_measurement"]) and doc["n_measurement"] >= 1):
        raise ValueError(f"{path}: n_measurement must be a positive integer, got {doc['n_measurement']!r}")
    if "seed" in doc and not (is_int(doc["seed"]) and 0 <= doc["seed"] < 2 ** 32):
        raise ValueError(f"{path}: seed must be an integer in 0 .. 2**32 - 1, got {doc['seed']!r}")
    if "skip_s" in doc and not (is_num(doc["skip_s"]) and doc["skip_s"] >= 0):
        raise ValueError(f"{path}: skip_s must be a number of seconds >= 0, got {doc['skip_s']!r}")
    rnd = doc.get("random")
    if rnd is not None and not (isinstance(rnd, dict) and is_int(rnd.get("n")) and rnd["n"] >= 1):
        raise ValueError(f"{path}: [random] needs n = the number of settings (a positive integer)")


def read_spec(path, *, max_tasks: int = MAX_TASKS) -> SweepSpec:
    """Read and check a spec; a ValueError naming the file and what is wrong (before any task).
    More than ``max_tasks`` tasks are refused before any setting is made."""

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such sweep spec")
    try:
        doc = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid TOML ({e})") from None
    unknown = set(doc) - _SPEC_KEYS
    if unknown:
        raise ValueError(f"{path}: unknown keys {sorted(unknown)} (known: {sorted(_SPEC_KEYS)})")
    # inputs: paths or globs, relative to the spec's folder
    patterns = doc.get("inputs")
    if not isinstance(patterns, list) or not patterns or not all(isinstance(p, str) for p in patterns):
        raise ValueError(f"{path}: 'inputs' must be a non-empty list of paths or glob patterns")
    inputs = []
    for pat in patterns:
        full = pat if os.path.isabs(pat) else str(path.parent / pat)
        hits = sorted(glob.glob(full)) if any(c in pat for c in "*?[") else ([full] if os.path.exists(full) else [])
        if not hits:
            raise ValueError(f"{path}: input {pat!r} matches nothing")
        inputs += [Path(h) for h in hits]
    inputs = list(dict.fromkeys(p.resolve() for p in inputs))
    for p in inputs:
        if not (p.is_dir() and (p / "recording.json").is_file()) and not (p.is_file() and p.suffix == ".npz"):
            raise ValueError(f"{path}: input {p} is neither a tracks .npz file nor a recording folder")
    task = doc.get("task", "run")
    if task not in TASKS:
        raise ValueError(f"{path}: task must be one of {list(TASKS)}, got {task!r}")
    _check_types(path, doc)
    known = _model_fields()
    allowed = set(known) | {"fitted"}
    settings: list[dict] = []
    grid = doc.get("grid", {})
    if not isinstance(grid, dict):
        raise ValueError(f"{path}: [grid] must be a table of option = [values]")
    for k, v in grid.items():
        if k not in allowed:
            raise ValueError(f"{path}: [grid] {k}: not a model option (known: {sorted(allowed)})")
        if not isinstance(v, list) or not v:
            raise ValueError(f"{path}: [grid] {k}: expected a non-empty list of values, got {v!r}")
    n_settings = math.prod(len(v) for v in grid.values()) if grid else 0
    rnd = doc.get("random")
    if isinstance(rnd, dict) and isinstance(rnd.get("n"), int) and not isinstance(rnd.get("n"), bool):
        n_settings += rnd["n"]
    n_tasks = n_settings * len(inputs)
    if n_tasks > max_tasks:                     # counted before anything is built
        raise ValueError(f"{path}: {n_tasks:,} tasks ({len(inputs)} inputs x {n_settings:,} settings) is more than "
                         f"--max-tasks {max_tasks:,}: at 0.1-0.25 CPU-s a tracks task (a recording's: seconds) that "
                         f"is {n_tasks * 0.1 / 3600:,.1f}+ CPU-hours; raise --max-tasks if it is meant")
    if grid:
        keys = list(grid)
        settings += [dict(zip(keys, combo)) for combo in itertools.product(*(grid[k] for k in keys))]
    if rnd is not None:
        settings += _random_settings(path, rnd, allowed, int(doc.get("seed", 0)))
    if not settings:
        raise ValueError(f"{path}: the sweep is empty: give a [grid] and/or [random] with at least one setting")
    fit = doc.get("fit", {})
    if not isinstance(fit, dict) or set(fit) - _FIT_KEYS:
        raise ValueError(f"{path}: [fit] takes {sorted(_FIT_KEYS)}")
    # every setting must make a valid model now, not in a worker an hour from now
    for s in settings:
        try:
            model_from_options(setting_options(s))
        except (ValueError, TypeError) as e:
            raise ValueError(f"{path}: setting {s}: {e}") from None
        if s.get("fitted") not in (None, True, False):
            raise ValueError(f"{path}: fitted must be true or false, got {s['fitted']!r}")
    horizons = tuple(float(h) for h in doc.get("horizons_s", DEFAULT_HORIZONS_S))    # types: _check_types
    n_meas = doc.get("n_measurement")
    return SweepSpec(path=path, inputs=tuple(inputs), settings=tuple(settings), horizons_s=horizons,
                     skip_s=float(doc.get("skip_s", DEFAULT_SKIP_S)), n_measurement=n_meas, seed=int(doc.get("seed", 0)),
                     task=task, fit=dict(fit))


def _random_settings(path, rnd, allowed, seed) -> list[dict]:
    """``rnd["n"]`` settings drawn from ``[random]`` (its n checked by :func:`_check_types`)."""
    rng = np.random.default_rng(seed)
    draws = {}
    for k, v in rnd.items():
        if k == "n":
            continue
        if k not in allowed:
            raise ValueError(f"{path}: [random] {k}: not a model option")
        if isinstance(v, list) and v:
            draws[k] = lambda v=v: v[int(rng.integers(len(v)))]
        elif isinstance(v, dict) and len(v) == 1 and next(iter(v)) in ("uniform", "log_uniform"):
            kind, (lo, hi) = next(iter(v.items()))
            if not (lo < hi and (kind == "uniform" or lo > 0)):
                raise ValueError(f"{path}: [random] {k}: bad range {v}")
            draws[k] = ((lambda lo=lo, hi=hi: float(rng.uniform(lo, hi))) if kind == "uniform" else
                        (lambda lo=lo, hi=hi: float(np.exp(rng.uniform(np.log(lo), np.log(hi))))))
        else:
            raise ValueError(f"{path}: [random] {k}: a list to choose from, or {{uniform|log_uniform = [lo, hi]}}")
    return [{k: f() for k, f in draws.items()} for _ in range(rnd["n"])]


# ------------------------------------------------------------------------------ identity
def code_version() -> str:
    """A hash of the source of every package a task runs (a changed estimator is a new key)."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for pkg in ("estimator", "formats", "vision", "app"):
        for f in sorted((root / pkg).rglob("*.py")):
            h.update(f.relative_to(root).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def input_checksum(path) -> str:
    """SHA-256 of a tracks file; of a recording's recording.json, calibration and frame listing
    (names and sizes: the frames themselves are not read on the client)."""
    p = Path(path)
    h = hashlib.sha256()
    if p.is_file():
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    else:
        for f in sorted(x for x in p.rglob("*") if x.is_file()):
            rel = f.relative_to(p).as_posix()
            h.update(rel.encode())
            if f.suffix in (".json", ".yaml", ".csv"):
                h.update(f.read_bytes())
            else:
                h.update(str(f.stat().st_size).encode())
    return h.hexdigest()[:16]


def task_key(checksum: str, setting: dict, spec: SweepSpec, version: str) -> str:
    blob = json.dumps({"input": checksum, "setting": setting, "horizons_s": spec.horizons_s, "skip_s": spec.skip_s,
                       "n_measurement": spec.n_measurement, "seed": spec.seed, "task": spec.task, "fit": spec.fit,
                       "code": version}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


def sweep_tasks(spec: SweepSpec) -> list[dict]:
    """Every (input, setting) task with its cache key."""
    version = code_version()
    out = []
    for p in spec.inputs:
        cs = input_checksum(p)
        for s in spec.settings:
            out.append({"input": str(p), "checksum": cs, "setting": dict(s), "key": task_key(cs, s, spec, version)})
    return out


# --------------------------------------------------------------------------------- a task
def setting_options(setting: dict, spec: "SweepSpec | None" = None):
    """A setting of the sweep as the run plan's options (:class:`app.pipeline.RunOptions`): the
    model fields it sets, its frequency (``omega_hz``, or ``omega`` in rad/s) and structure."""
    changes = {k: v for k, v in setting.items() if k != "fitted"}
    omega_hz = changes.pop("omega_hz", None)
    if "omega" in changes:
        om = changes.pop("omega")
        omega_hz = om / (2 * math.pi) if isinstance(om, (int, float)) and not isinstance(om, bool) else om
    extra = {} if spec is None else dict(n_measurement=spec.n_measurement, seed=spec.seed,
                                         horizons_s=spec.horizons_s, skip_s=spec.skip_s)
    return RunOptions(changes=changes, frequency=changes.pop("frequency", None), omega_hz=omega_hz,
                      rest_offsets=changes.pop("rest_offsets", None), frame_states=changes.pop("frame_states", None),
                      smooth=False, **extra)


def run_task(task: dict, spec: SweepSpec, cache_dir: str) -> dict:
    """One task on a worker: read the input from its path, run (or fit), score, cache the row.

    The row file is created exclusively: if another worker finished the same task first (a
    task re-run after a worker was lost), its row is kept and returned, and this run is not
    counted (``"counted": False``). A task that fails returns a row with its ``error`` (not
    cached: a resumed sweep tries it again)."""
    try:
        return _run_task(task, spec, cache_dir)
    except Exception as e:  # noqa: BLE001 - one bad input must not end the sweep: its row says why
        row = {"input": Path(task["input"]).name, "path": task["input"], "checksum": task["checksum"],
               "key": task["key"], **{f"param_{k}": v for k, v in task["setting"].items()},
               "error": f"{type(e).__name__}: {e}"[:500], "counted": False, "worker_pid": os.getpid()}
        return row


def _run_task(task: dict, spec: SweepSpec, cache_dir: str) -> dict:
    from estimator import select_measurement
    from estimator.identify import fit as ml_fit
    from estimator.run import one_blas_thread
    from formats import load_tracks

    from .evaluation.metrics import error_stats, reference_deflection, scored_frames
    from .pipeline import marker_geometry

    t0 = time.perf_counter()
    quiet = lambda *a: None  # noqa: E731
    src = Path(task["input"])
    setting = task["setting"]
    truth = None
    with one_blas_thread():
        if src.is_dir():
            from vision.recording import Recording

            rec = Recording(src)
            truth = rec.truth
            tracks = None
        else:
            tracks = load_tracks(src)
        facts = InputFacts.of_recording(rec) if tracks is None else InputFacts.of_tracks(tracks)
        plan = resolve_plan(setting_options(setting, spec), facts, log=quiet)
        model = plan.model
        row: dict = {"input": src.name, "path": str(src), "checksum": task["checksum"], "key": task["key"],
                     **{f"param_{k}": v for k, v in setting.items()}}
        fitted = None
        if spec.task == "fit" or setting.get("fitted"):
            if tracks is None:
                from .pipeline import track_only

                tracks = track_only(rec, log=quiet)
            geo = marker_geometry(tracks)
            meas = select_measurement(tracks.n_markers, n_measurement=spec.n_measurement, seed=spec.seed)
            fopts = {k: v for k, v in spec.fit.items() if k in ("free", "train_until", "objective",
                                                                "max_evaluations")}
            fitted = ml_fit(model.replace(frequency="fixed"), lambda m: geo.config(meas, m), tracks.t,
                            geo.measured_mm, **fopts)
            row.update({f"fit_{k}": v for k, v in fitted.values.items()})
            row.update({f"fit_se_{k}": (v if math.isfinite(v) else None) for k, v in fitted.std_errors.items()})
            row.update(fit_log_likelihood=fitted.log_likelihood, fit_bic=fitted.bic,
                       fit_evaluations=fitted.n_evaluations)
            model = fitted.params.replace(frequency=model.frequency, acquire_s=None)
        if spec.task == "run":
            from dataclasses import replace

            run = replace(plan, model=model).run(tracks if not src.is_dir() else rec, log=quiet)
            res = run.results
            ref, ref_name = reference_deflection(res, truth)
            rows = scored_frames(res.t, spec.skip_s)
            held, meas_m = ~res.is_measurement, res.is_measurement
            row["reference"] = ref_name
            for h, lead in enumerate(spec.horizons_s):
                ho, me = error_stats(res.ahead_mm[h], ref, held, rows), error_stats(res.ahead_mm[h], ref, meas_m, rows)
                row[f"held_out_mean_{lead:g}"] = ho.mean
                row[f"held_out_rms_{lead:g}"] = ho.rms
                row[f"measurement_mean_{lead:g}"] = me.mean
            row["log_likelihood"] = float(run.filter.total_log_likelihood)
            row["health_events"] = len(run.filter.health_events)
    row["runtime_s"] = time.perf_counter() - t0
    row["worker_pid"] = os.getpid()
    return _cache_row(Path(cache_dir), row)


def _cache_row(cache: Path, row: dict) -> dict:
    """Write the row to ``cache/KEY.json`` unless a row for the key exists (first finisher wins)."""
    from formats import write_text_atomic

    target = cache / f"{row['key']}.json"
    text = json.dumps(row, default=_json_default)
    try:
        fd = os.open(str(target) + ".claim", os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        for _ in range(100):                     # the other finisher is writing it
            if target.exists():
                break
            time.sleep(0.05)
        out = json.loads(target.read_text()) if target.exists() else dict(row)
        out["counted"] = False
        return out
    os.close(fd)
    write_text_atomic(target, text)
    row["counted"] = True
    with open(cache / "completions.log", "a") as log:          # one line per counted completion
        log.write(row["key"] + "\n")
    return row


def _json_default(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return str(v)


# ------------------------------------------------------------------------------ the sweep
def run_sweep(spec: SweepSpec, out_dir, *, scheduler: str | None = None, n_workers: int | None = None,
              progress=None, log=print, client=None) -> list[dict]:
    """Run every task not yet cached, on Dask; returns all the sweep's rows (cached and new).

    ``scheduler``: the address of an existing cluster; default a LocalCluster with one
    single-threaded worker process per core (``n_workers``). ``client``: an existing
    ``dask.distributed.Client`` (tests)."""
    from dask.distributed import Client, LocalCluster, as_completed

    out = Path(out_dir)
    cache = out / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    tasks = sweep_tasks(spec)
    for t in tasks:                              # a damaged row is reported by file and run again
        row_file = cache / f"{t['key']}.json"
        if row_file.exists():
            try:
                json.loads(row_file.read_text())
            except (ValueError, UnicodeDecodeError) as e:
                log(f"sweep: cache row {row_file} is unreadable ({type(e).__name__}: {str(e)[:120]}): moved to "
                    f"{row_file.name}.corrupt, its task runs again")
                row_file.replace(row_file.with_name(row_file.name + ".corrupt"))
    todo = [t for t in tasks if not (cache / f"{t['key']}.json").exists()]
    for t in todo:                               # a claim left by a worker killed mid-write
        claim = cache / f"{t['key']}.json.claim"
        if claim.exists():
            claim.unlink()
    log(f"sweep: {len(tasks)} tasks ({len(spec.inputs)} inputs x {len(spec.settings)} settings), "
        f"{len(tasks) - len(todo)} cached, {len(todo)} to run")
    own = None
    failed: dict = {}
    if todo:
        if client is None:
            if scheduler:
                own = client = Client(scheduler)
            else:
                cluster = LocalCluster(n_workers=n_workers or os.cpu_count() or 1, threads_per_worker=1,
                                       processes=True, dashboard_address=":0")
                own = client = Client(cluster)
            log(f"dask dashboard: {client.dashboard_link}")
        try:
            futures = [client.submit(run_task, t, spec, str(cache), key=f"membrane-task-{t['key']}", pure=False,
                                     retries=3) for t in todo]
            done = 0
            for fut in as_completed(futures):
                done += 1
                row = fut.result()
                if "error" in row:
                    failed[row["key"]] = row
                    log(f"sweep: task {row['input']} {row['key'][:10]} failed: {row['error']}")
                if progress is not None:
                    progress(done, len(futures))
        finally:
            if own is not None:
                cluster = getattr(own, "cluster", None)
                own.close()
                if cluster is not None:
                    cluster.close()
    rows = []
    for t in tasks:                                      # the table: one row per task, from the cache
        row_file = cache / f"{t['key']}.json"
        rows.append(json.loads(row_file.read_text()) if row_file.exists() else failed.get(t["key"], {
            "input": Path(t["input"]).name, "path": t["input"], "key": t["key"],
            "error": "no result (the task did not finish)"}))
    if failed:
        log(f"sweep: {len(failed)} of {len(tasks)} tasks failed (their rows' 'error' says why)")
    return rows


# ---------------------------------------------------------------------------------- tables
def write_tables(rows: list[dict], out_dir) -> tuple[Path, Path | None]:
    """``results.csv`` always and ``results.parquet`` when pyarrow is installed (typed,
    compressed, columnar: what large sweeps are analysed from); returns their paths."""
    import csv
    import io

    from formats import write_bytes_atomic, write_text_atomic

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
    from formats import write_bytes_atomic, write_text_atomic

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
    import io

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
