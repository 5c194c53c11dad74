"""Stereo vision: recordings, calibration, marker detection, stereo matching, rim, tracking.

numpy, scipy and OpenCV only; never imports the estimator (predictions come in as arrays).
The simulator that makes synthetic recordings lives in :mod:`vision.simulator`.
"""

from .calibration import StereoCalibration, load_calibration, save_calibration
from .formats import FormatError, Results, Tracks, load_results, load_tracks, save_results, save_tracks
from .geometry import MembraneFrame, fit_frame_to_points
from .markers import Detections, MarkerParams, detect_markers, measure_in_windows
from .recording import Recording, RecordingError, Truth, load_truth
from .stereo import match_stereo, sampson_distance, triangulate, undistort
from .tracking import FrameTracks, MarkerMap, StereoTracker, TrackerParams, initialise, track_recording

__all__ = [
    "Detections", "FormatError", "FrameTracks", "MarkerMap", "MarkerParams", "MembraneFrame", "Recording",
    "RecordingError", "Results", "StereoCalibration", "StereoTracker", "TrackerParams", "Tracks", "Truth",
    "detect_markers", "fit_frame_to_points", "initialise", "load_calibration", "load_results", "load_tracks",
    "load_truth", "match_stereo", "measure_in_windows", "sampson_distance", "save_calibration", "save_results",
    "save_tracks", "track_recording", "triangulate", "undistort",
]
