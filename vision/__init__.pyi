"""The names of :mod:`vision` (the lazy face of ``__init__.py`` reads them from here)."""
from .calibrate import CalibrationReport, calibrate_stereo
from .markers import Detections, MarkerParams, detect_markers, measure_in_windows
from .recording import Recording
from .rim import find_rim
from .stereo import match_stereo, sampson_distance, triangulate, undistort
from .texture import TextureParams, TextureTracker
from .texture_map import TextureMap, TextureTooWeak
from .tracking import FrameTracks, MarkerMap, StereoTracker, TrackerParams, initialise, track_recording

__all__ = ['CalibrationReport', 'Detections', 'FrameTracks', 'MarkerMap', 'MarkerParams', 'Recording', 'StereoTracker', 'TextureMap', 'TextureParams', 'TextureTooWeak', 'TextureTracker', 'TrackerParams', 'calibrate_stereo', 'detect_markers', 'find_rim', 'initialise', 'match_stereo', 'measure_in_windows', 'sampson_distance', 'track_recording', 'triangulate', 'undistort']
