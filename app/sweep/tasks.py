"""A sweep's tasks: their identity (the input's checksum, the setting, the scoring options, the
code version: :func:`task_key`), one task run on a worker (:func:`run_task`) and its cached row."""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from common.threads import one_blas_thread
from estimator import select_measurement
from estimator.fit.identify import fit as ml_fit
from formats import load_tracks, strict_json, write_text_atomic
from vision.recording import Recording

from ..evaluation.metrics import error_stats, reference_deflection, scored_frames
from ..pipeline.geometry import marker_geometry, seen_markers
from ..pipeline.plan import InputFacts, after_fit, for_fit, resolve_plan
from ..pipeline.run import run_plan, track_only
from .spec import SweepSpec, setting_options


def code_version() -> str:
    """A hash of the source of every package a task runs (a changed estimator is a new key)."""
    root = Path(__file__).resolve().parents[2]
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
    t0 = time.perf_counter()
    quiet = lambda *a: None  # noqa: E731
    src = Path(task["input"])
    setting = task["setting"]
    truth = None
    with one_blas_thread():
        if src.is_dir():
            rec = Recording(src)
            truth = rec.truth
            tracks = None
        else:
            tracks = seen_markers(load_tracks(src), source=src, log=quiet)
        source = rec if tracks is None else tracks
        plan = resolve_plan(setting_options(setting, spec), InputFacts.of(source), log=quiet)
        model = plan.model                       # a swept mu is run as given (the plan's rule)
        row: dict = {"input": src.name, "path": str(src), "checksum": task["checksum"], "key": task["key"],
                     **{f"param_{k}": v for k, v in setting.items()}}
        fitted = None
        if spec.task == "fit" or setting.get("fitted"):
            if tracks is None:
                tracks = track_only(rec, log=quiet)
            geo = marker_geometry(tracks)
            meas = select_measurement(tracks.n_markers, n_measurement=spec.n_measurement, seed=spec.seed)
            fopts = {k: v for k, v in spec.fit.items() if k in ("free", "train_until", "objective",
                                                                "max_evaluations")}
            fitted = ml_fit(for_fit(model), lambda m: geo.config(meas, m), tracks.t,
                            geo.measured_mm, **fopts)
            row.update({f"fit_{k}": v for k, v in fitted.values.items()})
            row.update({f"fit_se_{k}": (v if math.isfinite(v) else None) for k, v in fitted.std_errors.items()})
            row.update(fit_log_likelihood=fitted.log_likelihood, fit_bic=fitted.bic,
                       fit_evaluations=fitted.n_evaluations)
            model = after_fit(fitted.params, model)
        if spec.task == "run":
            run = run_plan(replace(plan, model=model), tracks if not src.is_dir() else rec, log=quiet)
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
    """Write the row to ``cache/KEY.json`` unless a row for the key exists (first finisher wins).

    The first to claim the key writes the row and logs the completion. A task re-run after its
    worker was lost finds the claim: it keeps the row that is there (not counted), logging the
    completion the lost worker did not get to log; where the lost worker died before writing the
    row, this run writes it and counts."""
    target = cache / f"{row['key']}.json"
    text = strict_json({k: _json_default(v) if not isinstance(v, (int, float, str, bool, type(None), list, dict)) else v
                        for k, v in row.items()})
    try:
        fd = os.open(str(target) + ".claim", os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        for _ in range(100):                     # the other finisher is writing it
            if target.exists():
                break
            time.sleep(0.05)
        if target.exists():
            out = json.loads(target.read_text())
            out["counted"] = False
            _log_completion(cache, row["key"], once=True)
            return out
        # the claimant died between its claim and its row: this run's row is the one
    else:
        os.close(fd)
    write_text_atomic(target, text)
    row["counted"] = True
    _log_completion(cache, row["key"], once=False)
    return row


def _log_completion(cache: Path, key: str, *, once: bool) -> None:
    """One line per counted completion in ``cache/completions.log`` (with ``once``, not when the
    key is there already)."""
    log = cache / "completions.log"
    if once and log.exists() and key in log.read_text().split():
        return
    with open(log, "a") as f:
        f.write(key + "\n")


def _json_default(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return str(v)

