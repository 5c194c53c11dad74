"""Tracks and results files: round trips through numpy, and clear errors for what breaks the spec."""

import numpy as np
import pytest

from formats import FormatError, MembraneFrame, Tracks, load_results, load_tracks, save_tracks


def _tracks(F=5, M=3):
    rng = np.random.default_rng(0)
    return Tracks(np.arange(F) / 10.0, rng.normal(size=(F, M, 3)))


def test_tracks_round_trip_with_frame(tmp_path, validate_format):
    tr = _tracks()
    tr.position_mm[2, 1] = np.nan
    tr.frame = MembraneFrame.from_plane([0, 0, 300.0], [0, 0, -1.0], 60.0)
    save_tracks(tmp_path / "t.npz", tr)
    validate_format(tmp_path / "t.npz")
    z = np.load(tmp_path / "t.npz")  # read back with numpy alone
    np.testing.assert_array_equal(z["position_mm"], tr.position_mm)
    back = load_tracks(tmp_path / "t.npz")
    np.testing.assert_allclose(back.frame.normal, [0, 0, -1.0])
    assert back.available()[2, 1] == False  # noqa: E712


@pytest.mark.parametrize(
    "arrays, match",
    [
        (dict(position_mm=np.zeros((3, 2, 3))), "'t' missing"),
        (dict(t=np.arange(3.0)), "'position_mm' missing"),
        (dict(t=np.array([0.0, 0.2, 0.1]), position_mm=np.zeros((3, 2, 3))), "not strictly increasing"),
        (dict(t=np.arange(3.0), position_mm=np.zeros((4, 2, 3))), r"expected \(F=3, M, 3\)"),
        (dict(t=np.arange(3.0), position_mm=np.zeros((3, 2))), "expected 3 dimensions"),
        (dict(t=np.arange(3.0), position_mm=np.full((3, 2, 3), np.inf)), "infinite"),
        (dict(t=np.arange(3.0), position_mm=np.zeros((3, 2, 3)), radius_mm=np.float64(5)), "frame incomplete"),
        (dict(t=np.arange(3.0), position_mm=np.zeros((3, 2, 3)), radius_mm=np.float64(5),
              membrane_center_mm=np.zeros(3), membrane_normal=np.array([0, 0, 2.0]),
              membrane_x_axis=np.array([1.0, 0, 0])), "not a unit vector"),
    ],
)
def test_broken_tracks_name_file_and_array(tmp_path, arrays, match):
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(FormatError, match=match) as e:
        load_tracks(path)
    assert "bad.npz" in str(e.value)


def test_corrupt_and_missing_files(tmp_path):
    (tmp_path / "c.npz").write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(FormatError, match="not a readable .npz"):
        load_tracks(tmp_path / "c.npz")
    with pytest.raises(FormatError, match="no such file"):
        load_results(tmp_path / "absent.npz")
