"""The project's public file formats (``shared/spec/recording-format.md``, version 1).

One home for what every layer reads and writes: the membrane frame and its conventions
(:mod:`formats.frame`), tracks (:mod:`formats.tracks`), results (:mod:`formats.results`)
and a recording directory's own files (:mod:`formats.recording`: ``recording.json``,
timestamps, ``truth.npz``). Readers refuse what breaks the spec with a
:class:`FormatError` naming the file and the key; writers are atomic (:mod:`formats.npz`).
numpy only, except :mod:`formats.calibration` (the stereo calibration and ``calibration.yaml``,
read and written by OpenCV's ``cv2.FileStorage``), which is imported by name, not with the package.
"""

from .frame import DEFAULT_RADIUS_MARGIN, MembraneFrame, fit_frame_to_points
from .npz import FormatError, read_npz, strict_json, write_bytes_atomic, write_npz_atomic, write_text_atomic
from .recording import (
                        DEFAULT_MARKER_DIAMETER_MM,
                        RecordingError,
                        RecordingMeta,
                        Truth,
                        load_truth,
                        read_recording_meta,
                        read_timestamps,
)
from .results import Results, load_results, save_results
from .tracks import Tracks, load_tracks, save_tracks

__all__ = [
    "DEFAULT_MARKER_DIAMETER_MM", "DEFAULT_RADIUS_MARGIN", "FormatError", "MembraneFrame", "RecordingError",
    "RecordingMeta", "Results", "Tracks", "Truth", "fit_frame_to_points", "load_results",
    "load_tracks", "load_truth", "read_npz", "read_recording_meta", "strict_json", "read_timestamps", "save_results", "save_tracks",
    "write_bytes_atomic", "write_npz_atomic", "write_text_atomic",
]
