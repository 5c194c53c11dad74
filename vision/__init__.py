"""Stereo vision: recordings, calibration, marker detection, stereo matching, rim, tracking.

numpy, scipy and OpenCV only, plus the file formats of :mod:`formats`; never imports the
estimator (predictions come in as plain arrays). The simulator that makes synthetic
recordings is the separate package :mod:`simulator`.
"""

from .calibrate import CalibrationReport, calibrate_stereo
from .calibration import CalibrationError, StereoCalibration, load_calibration, save_calibration
from .markers import Detections, MarkerParams, detect_markers, measure_in_windows
from .recording import Recording
from .rim import find_rim
from .stereo import match_stereo, sampson_distance, triangulate, undistort
from .tracking import FrameTracks, MarkerMap, StereoTracker, TrackerParams, initialise, track_recording

__all__ = [
    "CalibrationError", "CalibrationReport", "Detections", "FrameTracks", "MarkerMap", "MarkerParams", "Recording",
    "StereoCalibration", "StereoTracker", "TrackerParams", "calibrate_stereo", "detect_markers", "find_rim",
    "initialise", "load_calibration", "match_stereo", "measure_in_windows", "sampson_distance", "save_calibration",
    "track_recording", "triangulate", "undistort",
]
