"""Stereo vision: recordings, calibration, marker detection, stereo matching, rim, tracking.

numpy, scipy, OpenCV and numba (the search windows' compiled pass, :mod:`vision.windows`), plus
the file formats of :mod:`formats`; never imports the estimator (predictions come in as plain
arrays). The simulator that makes synthetic recordings is the separate package
:mod:`simulator`. The package's names are imported on first use.
"""

from __future__ import annotations

from formats.lazy import lazy_names

#: Where each public name lives; imported on first use, so that ``import vision.recording`` (a
#: tracks run, the app's start) does not load the tracker, the rim's optimiser and scipy.optimize.
_WHERE = {
    "CalibrationReport": "calibrate", "calibrate_stereo": "calibrate",
    "Detections": "markers", "MarkerParams": "markers", "detect_markers": "markers",
    "measure_in_windows": "markers", "Recording": "recording", "find_rim": "rim", "match_stereo": "stereo",
    "sampson_distance": "stereo", "triangulate": "stereo", "undistort": "stereo", "FrameTracks": "tracking",
    "MarkerMap": "tracking", "StereoTracker": "tracking", "TrackerParams": "tracking", "initialise": "tracking",
    "track_recording": "tracking",
}
__getattr__, __dir__ = lazy_names(__name__, _WHERE)

__all__ = [
    "CalibrationReport", "Detections", "FrameTracks", "MarkerMap", "MarkerParams", "Recording",
    "StereoTracker", "TrackerParams", "calibrate_stereo", "detect_markers", "find_rim",
    "initialise", "match_stereo", "measure_in_windows", "sampson_distance", "track_recording", "triangulate", "undistort",
]
