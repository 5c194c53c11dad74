"""The occlusion timeline (app/viewer/timeline.py): its image is the session's occlusion states in
their colours, and a point on it maps to the frame and marker under it by the documented geometry
(a 2a x TIMELINE_H_MM image in the membrane's plane, centred TIMELINE_H_MM / 2 + 8 mm below the rim)."""

import numpy as np

from app.viewer.drawing import OCCLUSION_RGB, TIMELINE_H_MM, TIMELINE_ROW_PX


def test_the_image_is_the_occlusion_states_in_their_colours(headless_app):
    s = headless_app.s
    img = headless_app._timeline_image()
    codes = s.occlusion_states()
    assert img.shape == (s.n_markers * TIMELINE_ROW_PX, s.n_frames, 3)
    np.testing.assert_array_equal(img[0], OCCLUSION_RGB[codes[:, 0]])
    np.testing.assert_array_equal(img[-1], OCCLUSION_RGB[codes[:, -1]])


def test_a_point_on_the_timeline_is_its_frame_and_marker(headless_app):
    s = headless_app.s
    a = s.frame.radius_mm
    cy = -(a + 8.0 + 0.5 * TIMELINE_H_MM)
    on = lambda x, y: s.frame.to_world(np.array([x, y]))  # noqa: E731 - a point of the rim plane
    assert headless_app.timeline_cell(on(0.0, cy)) == (s.n_frames // 2, s.n_markers // 2)
    eps = 1e-6
    assert headless_app.timeline_cell(on(-a + eps, cy + 0.5 * TIMELINE_H_MM - eps)) == (0, 0)
    assert headless_app.timeline_cell(on(a - eps, cy - 0.5 * TIMELINE_H_MM + eps)) == (s.n_frames - 1,
                                                                                       s.n_markers - 1)
    assert headless_app.timeline_cell(on(0.0, 0.0)) is None                    # the membrane, not the timeline
