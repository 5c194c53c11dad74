"""Where a run's markers are (app/pipeline/geometry.py): membrane coordinates and deflections in the
file's frame against the synthetic truth, and the plane fitted through the markers without one."""

import numpy as np
import pytest

from app.pipeline import marker_geometry
from formats import Tracks

from ...conftest import synthetic_tracks


def test_geometry_with_and_without_a_frame_in_the_file():
    tracks, frame, xy, u = synthetic_tracks()
    geo = marker_geometry(tracks)
    np.testing.assert_allclose(geo.xy_mm, xy, atol=1e-9)
    seen = np.isfinite(geo.measured_mm)
    np.testing.assert_allclose(geo.measured_mm[seen], u[seen], atol=1e-9)
    # without a frame: the plane through the markers' mean positions, radius 1.25 x the farthest marker
    geo2 = marker_geometry(Tracks(tracks.t, tracks.position_mm))
    mean_pos = np.nanmean(tracks.position_mm, axis=0)
    np.testing.assert_allclose(geo2.frame.center_mm, mean_pos.mean(axis=0), atol=1e-9)
    np.testing.assert_allclose((mean_pos - geo2.frame.center_mm) @ geo2.frame.normal,
                               np.nanmean(geo2.measured_mm, axis=0), atol=1e-9)
    assert geo2.frame.radius_mm == pytest.approx(1.25 * np.hypot(*geo2.xy_mm.T).max())


def test_a_marker_never_seen_is_named():
    tracks, _, _, _ = synthetic_tracks()
    tracks.position_mm[:, 4] = np.nan
    with pytest.raises(ValueError, match=r"markers \[4\] have no finite position"):
        marker_geometry(tracks)
