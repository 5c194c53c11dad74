"""The sweep spec: read and checked before any task (:func:`read_spec`), and a setting as the
run plan's options (:func:`setting_options`)."""

from __future__ import annotations

import glob
import itertools
import math
import os
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from common.units import rad_s_to_hz
from estimator import ModelParams
from estimator.fit.identify import FITTABLE
from estimator.fit.identify import OBJECTIVES as FIT_OBJECTIVES

from ..pipeline.plan import DEFAULT_HORIZONS_S, DEFAULT_SKIP_S, RunOptions, frequency_policy, model_from_options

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
    _check_fit(path, fit)
    # every setting must make a valid model now, not in a worker an hour from now
    for s in settings:
        try:
            opts = setting_options(s)
            model = model_from_options(opts)
            if opts.omega_hz is not None and opts.omega_hz != "auto":       # what the plan does with it
                frequency_policy(model, _as_hz(opts.omega_hz))
        except (ValueError, TypeError, OverflowError) as e:
            raise ValueError(f"{path}: setting {s}: {e}") from None
        if s.get("fitted") not in (None, True, False):
            raise ValueError(f"{path}: fitted must be true or false, got {s['fitted']!r}")
    horizons = tuple(float(h) for h in doc.get("horizons_s", DEFAULT_HORIZONS_S))    # types: _check_types
    n_meas = doc.get("n_measurement")
    return SweepSpec(path=path, inputs=tuple(inputs), settings=tuple(settings), horizons_s=horizons,
                     skip_s=float(doc.get("skip_s", DEFAULT_SKIP_S)), n_measurement=n_meas, seed=int(doc.get("seed", 0)),
                     task=task, fit=dict(fit))


def _as_hz(v) -> float:
    """A setting's frequency: a finite number > 0 (Hz), else a ValueError saying so."""
    if not (_finite(v) and v > 0):
        raise ValueError(f"the cardiac frequency must be a number > 0 Hz (or 'auto'), got {v!r}")
    return float(v)


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_fit(path, fit: dict) -> None:
    """``[fit]``: each key of the type and in the range the fit takes (checked before any task)."""
    if not isinstance(fit, dict) or set(fit) - _FIT_KEYS:
        raise ValueError(f"{path}: [fit] takes {sorted(_FIT_KEYS)}")
    free = fit.get("free")
    if free is not None:
        if not (isinstance(free, list) and free and all(isinstance(f, str) for f in free)):
            raise ValueError(f"{path}: [fit] free must be a list of parameter names, e.g. [\"mu\", \"d\"], got {free!r}")
        unknown = [f for f in free if f not in FITTABLE]
        if unknown:
            raise ValueError(f"{path}: [fit] free: cannot fit {unknown}; the fittable parameters are {list(FITTABLE)}")
    if "objective" in fit and fit["objective"] not in FIT_OBJECTIVES:
        raise ValueError(f"{path}: [fit] objective must be one of {list(FIT_OBJECTIVES)}, got {fit['objective']!r}")
    if "train_until" in fit and not (_finite(fit["train_until"]) and fit["train_until"] > 0):
        raise ValueError(f"{path}: [fit] train_until must be a time > 0 s, got {fit['train_until']!r}")
    m = fit.get("max_evaluations")
    if m is not None and not (isinstance(m, int) and not isinstance(m, bool) and m >= 1):
        raise ValueError(f"{path}: [fit] max_evaluations must be a positive integer, got {m!r}")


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
            kind, rng_ = next(iter(v.items()))
            if not (isinstance(rng_, list) and len(rng_) == 2 and all(_finite(x) for x in rng_)):
                raise ValueError(f"{path}: [random] {k}: {kind} needs [lo, hi], two finite numbers, got {rng_!r}")
            lo, hi = rng_
            if not (lo < hi and (kind == "uniform" or lo > 0)):
                raise ValueError(f"{path}: [random] {k}: bad range {v} (lo < hi{', lo > 0' if kind != 'uniform' else ''})")
            draws[k] = ((lambda lo=lo, hi=hi: float(rng.uniform(lo, hi))) if kind == "uniform" else
                        (lambda lo=lo, hi=hi: float(np.exp(rng.uniform(np.log(lo), np.log(hi))))))
        else:
            raise ValueError(f"{path}: [random] {k}: a list to choose from, or {{uniform|log_uniform = [lo, hi]}}")
    return [{k: f() for k, f in draws.items()} for _ in range(rnd["n"])]


def setting_options(setting: dict, spec: "SweepSpec | None" = None):
    """A setting of the sweep as the run plan's options (:class:`app.pipeline.RunOptions`): the
    model fields it sets, its frequency (``omega_hz``, or ``omega`` in rad/s) and structure."""
    changes = {k: v for k, v in setting.items() if k != "fitted"}
    omega_hz = changes.pop("omega_hz", None)
    if "omega" in changes:
        om = changes.pop("omega")
        omega_hz = rad_s_to_hz(om) if isinstance(om, (int, float)) and not isinstance(om, bool) else om
    extra = {} if spec is None else dict(n_measurement=spec.n_measurement, seed=spec.seed,
                                         horizons_s=spec.horizons_s, skip_s=spec.skip_s)
    return RunOptions(changes=changes, frequency=changes.pop("frequency", None), omega_hz=omega_hz,
                      rest_offsets=changes.pop("rest_offsets", None), frame_states=changes.pop("frame_states", None),
                      smooth=False, **extra)

