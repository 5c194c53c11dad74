"""The headless pipeline, the evaluation, the app session, the viewer and the ``membrane`` command.

- :mod:`app.pipeline`: the run plan (:mod:`app.pipeline.plan`: every policy of a run, decided
  once) and runs over tracks and recordings (:mod:`app.pipeline.run`), results files;
- :mod:`app.points`: the point model (tracks without a rim) in the pipeline;
- :mod:`app.evaluation`: metrics, 3-D errors, baselines and the report of ``membrane evaluate``;
- :mod:`app.session`: the app's headless state (cached tracking, background re-runs);
- :mod:`app.viewer` (a package: scene, timeline, plots, panel, and the viser patches),
  :mod:`app.export`, :mod:`app.load`: the viser app, its playback export and a websocket load
  generator (the modules that import viser);
- :mod:`app.sweep`: sweeps on Dask;
- :mod:`app.cli`: the ``membrane`` command (a package: parser, shared options, one module per
  command group); :mod:`app.sample`: the sample recording.

The package's names are imported on first use (the command starts without them).
"""

from __future__ import annotations

from formats.lazy import lazy_names

#: Where each public name lives; imported on first use, so that ``import app`` (and the
#: ``membrane`` command's start) does not load every submodule and its dependencies.
_WHERE = {
    "FrameView": "session", "MarkerGeometry": "pipeline", "RunResult": "pipeline", "Selection": "session",
    "Session": "session", "run_recording": "pipeline", "run_tracks": "pipeline", "track_only": "pipeline",
    "RunOptions": "pipeline", "InputFacts": "pipeline", "RunPlan": "pipeline", "resolve_plan": "pipeline",
}

__all__ = [
    "FrameView", "MarkerGeometry", "RunResult", "Selection", "Session", "run_recording", "run_tracks",
    "track_only", "RunOptions", "InputFacts", "RunPlan", "resolve_plan"
]

__getattr__, __dir__ = lazy_names(__name__, _WHERE)
