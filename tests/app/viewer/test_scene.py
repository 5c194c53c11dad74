"""The scene (app/viewer/scene.py): what a frame sends is the session's frame, in metres."""

import numpy as np

from app.viewer.drawing import M_PER_MM


def test_a_frame_sends_the_sessions_markers_and_membrane_in_metres(headless_app):
    app, s = headless_app, headless_app.s
    k = 100
    app.render_frame(k)
    v = s.frame_view(k)
    lift = s.frame.normal * 1.0                                  # markers drawn 1 mm above the surface
    seen = np.all(np.isfinite(v.measured), axis=1) & v.is_measurement
    np.testing.assert_allclose(app.pc["measured"].points, (v.measured[seen] + lift) * M_PER_MM, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(app.pc["predicted"].points, (v.predicted + lift) * M_PER_MM, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(app.mesh_vertices, v.mesh_vertices * M_PER_MM, rtol=1e-6, atol=1e-9)
    held = ~v.is_measurement & np.all(np.isfinite(v.measured), axis=1)
    assert app.pc["held_out"].points.shape == (held.sum(), 3)


def test_the_first_view_looks_at_the_membrane(headless_app):
    pos, look, up = headless_app.membrane_view_pose()
    centre = headless_app.s.frame.center_mm * M_PER_MM
    assert np.linalg.norm(np.asarray(look) - centre) < headless_app.s.frame.radius_mm * 2 * M_PER_MM
    assert np.linalg.norm(np.asarray(pos) - np.asarray(look)) > 0


def test_error_segments_join_the_held_out_markers_to_their_predictions(headless_app):
    app, s = headless_app, headless_app.s
    k = 120
    app.render_frame(k)
    v = s.frame_view(k)
    held = ~v.is_measurement & np.all(np.isfinite(v.measured), axis=1)
    seg = np.asarray(app.err_lines.points, float) / M_PER_MM               # (n, 2, 3) mm
    np.testing.assert_allclose(seg[:, 0], v.measured[held], atol=1e-3)   # the measurement (no truth here)
    np.testing.assert_allclose(seg[:, 1], v.predicted[held], atol=1e-3)


def test_an_exports_membrane_is_updated_in_place(headless_app):
    """A headless app (an export's) keeps one membrane node and moves its vertices: nothing for the
    client to remove and parse again (issue 24: the export's membrane in every moment)."""
    app, s = headless_app, headless_app.s
    app.render_frame(10)
    node = app.membrane
    app.render_frame(11)
    assert app.membrane is node
    np.testing.assert_allclose(np.asarray(node.vertices, float), s.frame_view(11).mesh_vertices * M_PER_MM,
                               rtol=1e-6, atol=1e-9)


def test_the_points_of_interest_are_drawn_at_their_predictions(textured_recording):
    """A markerless recording: its points of interest as diamonds at their predicted positions, the
    texture points as the measured markers."""
    import viser

    from app.session import Session
    from app.viewer import MembraneApp

    s = Session(textured_recording, log=lambda *a: None)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    app = MembraneApp(server, s, scene_images=False, headless=True)
    try:
        k = 60
        app.render_frame(k)
        v = s.frame_view(k)
        lift = s.frame.normal * 1.0
        np.testing.assert_allclose(app.poi_pc.points, (v.predicted[s.poi] + 2 * lift) * M_PER_MM, rtol=1e-6,
                                   atol=1e-9)
        assert app.poi_pc.points.shape == (int(s.poi.sum()), 3)
    finally:
        app.close()
        server.stop()
