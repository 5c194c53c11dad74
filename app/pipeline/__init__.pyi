"""The names of :mod:`app.pipeline` (the lazy face of ``__init__.py`` reads them from here)."""
from .geometry import MarkerGeometry, make_config, marker_geometry, reported_frame
from .plan import (
    DEFAULT_ACQUIRE_S,
    DEFAULT_FREQUENCY,
    DEFAULT_HORIZONS_S,
    DEFAULT_SKIP_S,
    SCORED_HORIZONS_S,
    InputFacts,
    RunOptions,
    RunPlan,
    after_fit,
    check_against_data,
    for_fit,
    frequency_policy,
    model_from_options,
    params_mapping,
    planned_measurement_count,
    read_params,
    read_point_params,
    resolve_plan,
    scored_horizons_s,
    structure_policy,
    with_user_changes,
)
from .run import (
    RunResult,
    assemble_results,
    recording_calibration,
    run_plan,
    run_recording,
    run_tracks,
    run_warnings,
    smoothed_run,
    track_only,
)

__all__ = [
    "DEFAULT_ACQUIRE_S", "DEFAULT_FREQUENCY", "DEFAULT_HORIZONS_S", "DEFAULT_SKIP_S", "SCORED_HORIZONS_S", "InputFacts",
    "MarkerGeometry", "RunOptions", "RunPlan", "RunResult", "after_fit", "assemble_results", "check_against_data",
    "for_fit", "frequency_policy", "make_config", "marker_geometry", "model_from_options", "params_mapping",
    "planned_measurement_count", "read_params", "read_point_params", "recording_calibration", "reported_frame",
    "resolve_plan", "run_plan", "run_recording", "run_tracks", "run_warnings", "scored_horizons_s", "smoothed_run",
    "structure_policy", "track_only", "with_user_changes",
]
