"""The headless pipeline: a run plan resolved once, then run over a recording or tracks.

This is what ``membrane run``, ``membrane evaluate``, the app's session, sweeps and the
benchmarks drive; it imports no GUI code, so tests run it directly.

- :mod:`app.pipeline.plan`: :class:`RunOptions` (what the user said), :class:`InputFacts`
  (what the input is), :func:`resolve_plan` into a :class:`RunPlan`, and every policy a run
  has (defaults, frequencies, static states, measurement count, horizons, skip);
- :mod:`app.pipeline.run`: marker geometry, the runs over tracks and recordings, the results.
"""

from __future__ import annotations

from formats.lazy import lazy_names

#: Where each public name lives; imported on first use (the ``membrane`` command's options read
#: the plan's defaults without loading the runs and their dependencies).
_WHERE = {n: "plan" for n in ("RunOptions", "InputFacts", "RunPlan", "resolve_plan", "model_from_options",
    "frequency_policy", "structure_policy", "check_against_data", "planned_measurement_count", "scored_horizons_s",
    "params_mapping", "read_params", "DEFAULT_FREQUENCY", "DEFAULT_ACQUIRE_S", "DEFAULT_HORIZONS_S",
    "DEFAULT_SKIP_S", "SCORED_HORIZONS_S")} | {n: "run" for n in ("MarkerGeometry", "RunResult", "marker_geometry",
    "make_config", "assemble_results", "reported_frame", "run_warnings", "smoothed_run", "run_tracks",
    "run_recording", "recording_calibration", "track_only")}

__all__ = ["RunOptions", "InputFacts", "RunPlan", "resolve_plan", "model_from_options", "frequency_policy",
           "structure_policy", "check_against_data", "planned_measurement_count", "scored_horizons_s",
           "params_mapping", "read_params", "DEFAULT_FREQUENCY", "DEFAULT_ACQUIRE_S", "DEFAULT_HORIZONS_S",
           "DEFAULT_SKIP_S", "SCORED_HORIZONS_S", "MarkerGeometry", "RunResult", "marker_geometry", "make_config",
           "assemble_results", "reported_frame", "run_warnings", "smoothed_run", "run_tracks", "run_recording",
           "recording_calibration", "track_only"]

__getattr__, __dir__ = lazy_names(__name__, _WHERE)
