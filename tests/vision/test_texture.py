"""The texture tracker on a textured membrane drawn by ray casting (tests/vision/_textured.py): the
deflection it measures against the one drawn, and no measurement where the instrument cuts a
patch, a highlight sits on it, or the texture is too weak."""

import numpy as np
import pytest

from vision.texture import TextureParams, TextureTracker

from ._textured import bump, render


@pytest.mark.parametrize("amplitude", [-3.1, 0.6, 4.2])
def test_measured_deflection_is_the_drawn_one(scene, amplitude):
    cal, frame, alb, tmap = scene
    u_true = bump(amplitude)
    left = render(cal, frame, u_true, alb, "left", noise=1.0, seed=7)
    right = render(cal, frame, u_true, alb, "right", noise=1.0, seed=8)
    tr = TextureTracker(cal, frame, tmap)
    truth = u_true(tmap.xy_mm[:, 0], tmap.xy_mm[:, 1])
    # a prediction 0.4 mm off with sigma 0.3: the search it bounds still finds the surface
    ft = tr.track(left, right, 0.0, truth + 0.4, np.full(len(tr), 0.3))
    m = ft.measured
    assert m.mean() > 0.9
    u = frame.to_membrane(ft.position_mm[m])[1]
    err = u - truth[m]
    assert np.abs(err).max() < 0.3 and np.sqrt(np.mean(err ** 2)) < 0.08
    xy = frame.to_membrane(ft.position_mm[m])[0]
    assert np.abs(xy - tmap.xy_mm[m]).max() < 1e-9          # the point stays where it is on the membrane


def test_no_prediction_searches_the_whole_range(scene):
    cal, frame, alb, tmap = scene
    u_true = bump(5.0)
    left, right = (render(cal, frame, u_true, alb, s, noise=1.0, seed=3) for s in ("left", "right"))
    ft = TextureTracker(cal, frame, tmap).track(left, right, 0.0)
    truth = u_true(tmap.xy_mm[:, 0], tmap.xy_mm[:, 1])
    m = ft.measured
    assert m.mean() > 0.8
    assert np.abs(frame.to_membrane(ft.position_mm[m])[1] - truth[m]).max() < 0.4


def _project(cal, frame, xy, u, side):
    return cal.project(frame.to_world(xy, u), side)


def test_an_instrument_in_one_image_gives_no_measurement_there(scene):
    cal, frame, alb, tmap = scene
    u_true = bump(1.0)
    # a dark rod across the right image only (in front of the membrane, seen by one camera)
    def rod(uu, vv):
        return np.abs((uu - 160) * 0.6 + (vv - 160) * 0.8) < 14
    left = render(cal, frame, u_true, alb, "left", noise=1.0, seed=1)
    right = render(cal, frame, u_true, alb, "right", noise=1.0, seed=2, occluder=rod)
    tr = TextureTracker(cal, frame, tmap)
    truth = u_true(tmap.xy_mm[:, 0], tmap.xy_mm[:, 1])
    ft = tr.track(left, right, 0.0, truth, np.full(len(tr), 0.2))
    pr = _project(cal, frame, tmap.xy_mm, truth, "right")
    dist = np.abs((pr[:, 0] - 160) * 0.6 + (pr[:, 1] - 160) * 0.8)
    patch_px = TextureParams().patch_half_px * np.sqrt(2)
    covered = dist < 14 - 1                                   # the patch's centre under the rod
    clear = dist > 14 + patch_px + 1
    assert covered.sum() >= 5 and not ft.measured[covered].any()
    assert ft.measured[clear].mean() > 0.9
    cut = ~covered & ~clear                                   # the rod's edge across the patch
    m = ft.measured & cut
    u = frame.to_membrane(ft.position_mm[m])[1]
    assert np.abs(u - truth[m]).max() < 0.3                   # where measured, never wrong


def test_a_highlight_never_pulls_a_match(scene):
    cal, frame, alb, tmap = scene
    u_true = bump(-2.0)
    left = render(cal, frame, u_true, alb, "left", noise=1.0, seed=5)
    right = render(cal, frame, u_true, alb, "right", noise=1.0, seed=6)
    truth = u_true(tmap.xy_mm[:, 0], tmap.xy_mm[:, 1])
    pl = _project(cal, frame, tmap.xy_mm, truth, "left")
    # saturated blobs in the left image over a third of the points, 3 px off their centres
    yy, xx = np.mgrid[:320, :320]
    hit = np.arange(len(tmap)) % 3 == 0
    for (x, y) in pl[hit]:
        left[(xx - x - 3) ** 2 + (yy - y) ** 2 < 16] = 255
    ft = TextureTracker(cal, frame, tmap).track(left, right, 0.0, truth, np.full(len(tmap), 0.3))
    m = ft.measured
    u = frame.to_membrane(ft.position_mm[m])[1]
    assert np.abs(u - truth[m]).max() < 0.3
    assert ft.measured[~hit].mean() > 0.9


def test_points_of_interest_come_first_and_are_measured(scene):
    cal, frame, alb, tmap = scene
    u_true = bump(2.5)
    pois = np.array([[5.0, -7.0], [-20.0, 18.0], [31.0, 4.0]])
    left, right = (render(cal, frame, u_true, alb, s, noise=1.0, seed=11) for s in ("left", "right"))
    tr = TextureTracker(cal, frame, tmap, extra_xy=pois)
    assert len(tr) == 3 + len(tmap) and np.array_equal(tr.xy_mm[:3], pois)
    truth = u_true(tr.xy_mm[:, 0], tr.xy_mm[:, 1])
    ft = tr.track(left, right, 0.0, truth, np.full(len(tr), 0.3))
    assert ft.measured[:3].all()
    assert np.abs(frame.to_membrane(ft.position_mm[:3])[1] - truth[:3]).max() < 0.2
