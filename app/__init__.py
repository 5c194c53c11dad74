"""The headless pipeline, the evaluation, the app session and the ``membrane`` command.

Only :mod:`app.viewer` imports viser (and is imported by ``membrane app`` alone), so
everything else runs and is tested without a browser.
"""

from .pipeline import RecordingRun, run_estimator, run_recording, run_tracks, track_only
from .session import FrameView, ModelParams, Session

__all__ = ["FrameView", "ModelParams", "RecordingRun", "Session", "run_estimator", "run_recording", "run_tracks",
           "track_only"]
