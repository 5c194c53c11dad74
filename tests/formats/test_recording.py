"""recording.json and truth.npz, read directly (the reader of the frames is tests/vision/test_recording.py)."""

import json

import numpy as np
import pytest

from formats import DEFAULT_MARKER_DIAMETER_MM, FormatError, RecordingError, load_truth, read_recording_meta


def _meta(root, **changes):
    root.mkdir(parents=True, exist_ok=True)
    meta = {"format": "membrane-recording", "version": 1, "fps": 72, "frame_count": 4, "left": "left/%06d.png",
            "right": "right/%06d.png", **changes}
    (root / "recording.json").write_text(json.dumps({k: v for k, v in meta.items() if v is not ...}))
    return root


def test_hints_and_defaults(tmp_path):
    m = read_recording_meta(_meta(tmp_path / "a"))
    assert m.marker_diameter_mm == DEFAULT_MARKER_DIAMETER_MM == 5.0
    assert m.excitation_hz is None and m.radius_mm is None and m.calibration == "calibration.yaml"
    m = read_recording_meta(_meta(tmp_path / "b", membrane={"radius_mm": 45, "marker_diameter_mm": 3.5},
                                  excitation_hz=1.2, extra_key=[1, 2]))
    assert (m.radius_mm, m.marker_diameter_mm, m.excitation_hz) == (45.0, 3.5, 1.2)
    assert m.raw["extra_key"] == [1, 2]  # extra keys are kept and otherwise ignored


@pytest.mark.parametrize("changes, match", [
    (dict(excitation_hz="fast"), "'excitation_hz' must be a positive number"),
    (dict(excitation_hz=-1), "'excitation_hz' must be a positive number"),
    (dict(membrane={"marker_diameter_mm": 0}), "marker_diameter_mm' must be a positive number"),
    (dict(membrane=[1]), "'membrane' must be an object"),
    (dict(fps=True), "'fps' must be a positive number"),
    (dict(frame_count=2.5), "'frame_count' must be a positive integer"),
    (dict(timestamps=3), "'timestamps' must be a CSV file name"),
    (dict(board={"cols": 8, "rows": 6}), "'board' must have"),
])
def test_bad_values_name_the_key(tmp_path, changes, match):
    with pytest.raises(RecordingError, match=match):
        read_recording_meta(_meta(tmp_path / "r", **changes))


def test_truth_is_checked(tmp_path):
    np.savez(tmp_path / "truth.npz", t=np.arange(4.0))
    with pytest.raises(FormatError, match="truth.npz: required array 'radius_mm' missing"):
        load_truth(tmp_path / "truth.npz")


def test_surface_and_points_of_interest(tmp_path):
    m = read_recording_meta(_meta(tmp_path / "a"))
    assert m.surface == "markers" and m.points_xy_mm is None
    pts = [[10.5, -3.25], [0, 0], [-44.0, 12]]
    m = read_recording_meta(_meta(tmp_path / "b", membrane={"radius_mm": 50, "surface": "texture"}, points_xy_mm=pts))
    assert m.surface == "texture"
    assert m.points_xy_mm.dtype == np.float64 and np.array_equal(m.points_xy_mm, np.array(pts, float))


@pytest.mark.parametrize("changes, match", [
    (dict(membrane={"surface": "tissue"}), "'surface' must be 'markers' or 'texture', got 'tissue'"),
    (dict(membrane={"surface": ["texture"]}), "'surface' must be 'markers' or 'texture'"),
    (dict(points_xy_mm=[[1, 2, 3]]), "'points_xy_mm' must be a non-empty list"),
    (dict(points_xy_mm=[]), "'points_xy_mm' must be a non-empty list"),
    (dict(points_xy_mm={"x": 1}), "'points_xy_mm' must be a non-empty list"),
    (dict(points_xy_mm=[[1, "a"]]), "'points_xy_mm' must be a non-empty list"),
    (dict(points_xy_mm=[[1, True]]), "'points_xy_mm' must be a non-empty list"),
    (dict(points_xy_mm=[[1e400, 0]]), "'points_xy_mm' must be a non-empty list"),
    (dict(membrane={"radius_mm": 30}, points_xy_mm=[[1, 2], [25, 20]]),
     r"point 1 \(25, 20\) mm lies 32.02 mm from the centre, beyond the membrane's radius 30 mm"),
])
def test_bad_surface_or_points_name_the_key(tmp_path, changes, match):
    with pytest.raises(RecordingError, match=match):
        read_recording_meta(_meta(tmp_path / "r", **changes))
