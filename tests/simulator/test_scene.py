"""What the simulator films (simulator/scene.py), against closed forms: the cameras look at the
membrane, the excitation's phase is the integral of its drifting rate, markers keep their gap,
instruments' tips sweep between their reaches, and bad presets are named."""

import math

import numpy as np
import pytest
from scipy.integrate import quad

from simulator.scene import (
    Excitation,
    heart_pulse_coefficients,
    make_cameras,
    make_instruments,
    membrane_pose,
    place_markers,
    sim_preset,
)


def test_both_cameras_look_at_the_membrane_centre_and_see_it_inside_the_image():
    p = sim_preset("paper")
    centre, normal = membrane_pose(p)
    assert np.linalg.norm(normal) == pytest.approx(1.0) and normal[2] < 0          # towards the cameras
    left, right = make_cameras(p)
    assert np.linalg.norm(right.center - left.center) == pytest.approx(
        np.linalg.norm([p.baseline_mm, 0.3, 1.0]), rel=1e-12)
    for cam in (left, right):
        x = cam.R @ centre + cam.t
        u = cam.K @ (x / x[2])
        w, h = cam.size
        assert x[2] > 0 and 0 < u[0] < w and 0 < u[1] < h
    x = right.R @ centre + right.t
    assert np.hypot(x[0], x[1]) / x[2] < 1e-12                       # the right camera converges on it


def test_the_phase_is_the_integral_of_the_drifting_rate():
    exc = Excitation(heart_pulse_coefficients(5, 10.0), f0=1.0, f1=1.3, duration=20.0, resp_hz=0.25,
                     resp_depth=0.1)
    rate = lambda s: 1.0 + 0.3 * min(max(s, 0.0), 20.0) / 20.0  # noqa: E731
    for t in (0.0, 3.7, 12.5, 20.0, 25.0):
        assert exc.phase(t) == pytest.approx(2 * math.pi * quad(rate, 0.0, t, points=[20.0])[0], rel=1e-10)
    assert not exc.periodic
    steady = Excitation(heart_pulse_coefficients(5, 10.0), 1.0, 1.0, 20.0, 0.25, 0.0)
    np.testing.assert_allclose(steady(np.array([0.3])), steady(np.array([1.3])), rtol=1e-12)   # one period on


def test_markers_keep_their_gap_within_their_radius_and_instruments_sweep_their_reach():
    p = sim_preset("paper")
    rng = np.random.default_rng(0)
    xy = place_markers(p, rng)
    assert xy.shape == (p.n_markers, 2)
    assert np.hypot(xy[:, 0], xy[:, 1]).max() <= p.marker_max_r_frac * p.radius_mm
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy)) * 1e9
    assert d.min() >= p.marker_min_gap_mm
    for inst in make_instruments(p, rng):
        a = p.radius_mm
        for t, reach in ((-inst.phase * inst.period_s / (2 * math.pi), inst.reach_min),
                         ((math.pi - inst.phase) * inst.period_s / (2 * math.pi), inst.reach_max)):
            tip, back = inst.segment(t, a)
            assert np.linalg.norm(back) == pytest.approx(1.0)
            rim = np.array([tip[0], tip[1], tip[2]]) + back * reach * a / math.cos(inst.pitch)
            assert math.hypot(rim[0], rim[1]) == pytest.approx(a, rel=1e-9) and rim[2] == pytest.approx(inst.height_mm)


def test_bad_presets_are_named():
    with pytest.raises(ValueError, match="unknown simulator preset"):
        sim_preset("nonsense")
    with pytest.raises(ValueError, match="aperture must be one of"):
        sim_preset("paper", aperture="round")
    with pytest.raises(ValueError, match="light_gain must be"):
        sim_preset("paper", light_gain=0.0)
