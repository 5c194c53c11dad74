"""The headless state behind the app (:class:`Session`): a tracked recording or tracks file, a
model, per-frame results; testable without a browser.

- :mod:`.core`: :class:`Session` (opening the input, model changes re-run in the background,
  fits, saving the model);
- :mod:`.reading`: what the app reads from it (frames, series, occlusions, metrics);
- :mod:`.views`: the choices and the views it hands out.
"""

from .core import Session
from .views import (
                    COLOR_BY,
                    COORDINATES,
                    ESTIMATES,
                    OCCLUSION_CODES,
                    FrameView,
                    MarkerSeries,
                    PanelMetrics,
                    PointSeries,
                    Selection,
                    SessionModel,
)

__all__ = ["Selection", "PanelMetrics", "SessionModel", "FrameView", "PointSeries", "MarkerSeries", "Session",
           "COLOR_BY", "ESTIMATES", "COORDINATES", "OCCLUSION_CODES"]
