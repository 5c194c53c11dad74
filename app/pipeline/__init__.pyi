"""The names of :mod:`app.pipeline` (the lazy face of ``__init__.py`` reads them from here)."""
from .plan import (
    DEFAULT_ACQUIRE_S,
    DEFAULT_FREQUENCY,
    DEFAULT_HORIZONS_S,
    DEFAULT_SKIP_S,
    SCORED_HORIZONS_S,
    InputFacts,
    RunOptions,
    RunPlan,
    check_against_data,
    frequency_policy,
    model_from_options,
    params_mapping,
    planned_measurement_count,
    read_params,
    resolve_plan,
    scored_horizons_s,
    structure_policy,
)
from .run import (
    MarkerGeometry,
    RunResult,
    assemble_results,
    make_config,
    marker_geometry,
    recording_calibration,
    reported_frame,
    run_recording,
    run_tracks,
    run_warnings,
    smoothed_run,
    track_only,
)

__all__ = ['DEFAULT_ACQUIRE_S', 'DEFAULT_FREQUENCY', 'DEFAULT_HORIZONS_S', 'DEFAULT_SKIP_S', 'InputFacts', 'MarkerGeometry', 'RunOptions', 'RunPlan', 'RunResult', 'SCORED_HORIZONS_S', 'assemble_results', 'check_against_data', 'frequency_policy', 'make_config', 'marker_geometry', 'model_from_options', 'params_mapping', 'planned_measurement_count', 'read_params', 'recording_calibration', 'reported_frame', 'resolve_plan', 'run_recording', 'run_tracks', 'run_warnings', 'scored_horizons_s', 'smoothed_run', 'structure_policy', 'track_only']
