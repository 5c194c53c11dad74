"""The headless pipeline, the evaluation, the app session, the viewer and the ``membrane`` command.

- :mod:`app.pipeline`: runs over tracks and recordings (one frame loop), results files;
- :mod:`app.evaluation`: metrics, baselines and the report of ``membrane evaluate``;
- :mod:`app.session`: the app's headless state (cached tracking, background re-runs);
- :mod:`app.viewer`: the viser app (the only module that imports viser);
- :mod:`app.cli`: the ``membrane`` command; :mod:`app.sample`: the sample recording.
"""

from .pipeline import MarkerGeometry, RunResult, run_recording, run_tracks, track_only
from .session import FrameView, Selection, Session

__all__ = ["FrameView", "MarkerGeometry", "RunResult", "Selection", "Session", "run_recording", "run_tracks",
           "track_only"]
