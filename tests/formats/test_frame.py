"""The spec's membrane frame."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from formats import MembraneFrame, fit_frame_to_points


def test_frame_follows_the_spec_conventions():
    centre = np.array([5.0, -3.0, 300.0])
    frame = MembraneFrame.from_plane(centre, [0.1, 0.2, 1.0], 60.0)  # normal given away from the cameras
    assert frame.normal @ (-centre) > 0  # flipped to face the cameras
    # x: the left camera's x axis projected into the plane
    ref_x = np.array([1.0, 0, 0]) - frame.normal[0] * frame.normal
    np.testing.assert_allclose(frame.x_axis, ref_x / np.linalg.norm(ref_x), atol=1e-12)
    np.testing.assert_allclose(frame.y_axis, np.cross(frame.normal, frame.x_axis))
    np.testing.assert_allclose(np.linalg.det(frame.rotation()), 1.0)
    pts = np.random.default_rng(0).normal(size=(10, 3)) * 20 + centre
    xy, u = frame.to_membrane(pts)
    np.testing.assert_allclose(frame.to_world(xy, u), pts, atol=1e-10)
    np.testing.assert_allclose(u, (pts - centre) @ frame.normal, atol=1e-12)


def test_fitted_plane_recovers_a_tilted_disk():
    rng = np.random.default_rng(1)
    R = Rotation.from_euler("xyz", [20, -10, 5], degrees=True).as_matrix()
    centre = np.array([2.0, 1.0, 280.0])
    local = np.column_stack([rng.uniform(-30, 30, 25), rng.uniform(-30, 30, 25), np.zeros(25)])
    pts = local @ R.T + centre
    frame = fit_frame_to_points(pts, radius_margin=1.25)
    normal = R[:, 2] * np.sign(R[:, 2] @ (-centre))
    np.testing.assert_allclose(frame.normal, normal, atol=1e-12)
    np.testing.assert_allclose(frame.center_mm, pts.mean(axis=0), atol=1e-12)
    r = np.linalg.norm(local[:, :2] - local[:, :2].mean(axis=0), axis=1).max()
    assert frame.radius_mm == pytest.approx(1.25 * r)


def test_bad_frames_are_refused():
    with pytest.raises(ValueError, match="perpendicular"):
        MembraneFrame([0, 0, 1.0], [0, 0, 1.0], [0, 1.0, 1.0], 5.0)
    with pytest.raises(ValueError, match="collinear"):
        fit_frame_to_points([[0, 0, 0], [1, 1, 1], [2, 2, 2.0]])
    with pytest.raises(ValueError, match="at least 3 points"):
        fit_frame_to_points([[0, 0, 0], [1, 1, 1.0]])


def test_a_moved_frame_is_the_plane_that_deflections_offset_and_tilted_by_the_shift_lie_on():
    """Closed form: points whose deflection from a frame is ``o + t_x x / a + t_y y / a`` lie on the
    moved frame (deflection 0 there); its centre is ``o`` along the normal, its normal tilted by
    ``atan(t / a)``, its x axis the spec's."""
    frame = MembraneFrame.from_plane([3.0, -2.0, 300.0], [0.1, 0.17, -0.98], 60.0)
    o, tx, ty = 0.3, -0.2, 0.15
    rng = np.random.default_rng(0)
    xy = rng.uniform(-40, 40, (50, 2))
    u = o + tx * xy[:, 0] / 60.0 + ty * xy[:, 1] / 60.0
    moved = frame.moved(o, tx, ty)
    assert np.abs(moved.to_membrane(frame.to_world(xy, u))[1]).max() < 1e-12
    assert moved.center_mm == pytest.approx(frame.center_mm + o * frame.normal, abs=1e-12)
    tilt = np.degrees(np.arccos(moved.normal @ frame.normal))
    assert tilt == pytest.approx(np.degrees(np.arctan(np.hypot(tx, ty) / 60.0)), rel=1e-9)
    n = moved.normal
    x = np.array([1.0, 0, 0]) - n[0] * n                   # spec: the camera's x projected into the plane
    assert n @ (-moved.center_mm) > 0 and moved.x_axis == pytest.approx(x / np.linalg.norm(x), abs=1e-12)
    with pytest.raises(ValueError, match="finite offset"):
        frame.moved(np.nan, 0.0, 0.0)
