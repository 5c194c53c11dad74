"""The names of :mod:`app` (the lazy face of ``__init__.py`` reads them from here)."""
from .pipeline import (
    InputFacts,
    MarkerGeometry,
    RunOptions,
    RunPlan,
    RunResult,
    resolve_plan,
    run_recording,
    run_tracks,
    track_only,
)
from .session import FrameView, Selection, Session

__all__ = ['FrameView', 'InputFacts', 'MarkerGeometry', 'RunOptions', 'RunPlan', 'RunResult', 'Selection', 'Session', 'resolve_plan', 'run_recording', 'run_tracks', 'track_only']
