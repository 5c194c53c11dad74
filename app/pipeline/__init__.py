"""The headless pipeline: a run plan resolved once, then run over a recording or tracks.

This is what ``membrane run``, ``membrane evaluate``, the app's session, sweeps and the
benchmarks drive; it imports no GUI code, so tests run it directly.

- :mod:`app.pipeline.plan`: :class:`RunOptions` (what the user said), :class:`InputFacts`
  (what the input is), :func:`resolve_plan` into a :class:`RunPlan`, and every policy a run
  has (defaults, frequencies, static states, measurement count, horizons, skip);
- :mod:`app.pipeline.run`: marker geometry, the runs over tracks and recordings, the results.
"""

from .plan import (DEFAULT_ACQUIRE_S, DEFAULT_FREQUENCY, DEFAULT_HORIZONS_S, DEFAULT_SKIP_S, SCORED_HORIZONS_S,
                   InputFacts, RunOptions, RunPlan, check_against_data, frequency_policy, model_from_options,
                   params_mapping, planned_measurement_count, read_params, resolve_plan, scored_horizons_s,
                   structure_policy)
from .run import (MarkerGeometry, RunResult, assemble_results, make_config, marker_geometry, recording_calibration,
                  reported_frame, run_recording, run_tracks, run_warnings, smoothed_run, track_only)

__all__ = ["RunOptions", "InputFacts", "RunPlan", "resolve_plan", "model_from_options", "frequency_policy",
           "structure_policy", "check_against_data", "planned_measurement_count", "scored_horizons_s",
           "params_mapping", "read_params", "DEFAULT_FREQUENCY", "DEFAULT_ACQUIRE_S", "DEFAULT_HORIZONS_S",
           "DEFAULT_SKIP_S", "SCORED_HORIZONS_S", "MarkerGeometry", "RunResult", "marker_geometry", "make_config",
           "assemble_results", "reported_frame", "run_warnings", "smoothed_run", "run_tracks", "run_recording",
           "recording_calibration", "track_only"]
