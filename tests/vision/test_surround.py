"""The surround's occlusion test against its closed form (vision.surround)."""

import numpy as np
import pytest

from vision.surround import RING_SAMPLES, cut_fraction, surround_arc


def test_surround_arc_of_a_straight_edge_is_its_closed_form_angle():
    """A dark half-plane u > u0 covers arccos(d / rho) / pi of a ring of radius rho whose centre
    lies d = u0 - u_c from its edge (closed form), whatever the shading beside it."""
    rho = 8.0
    for d in (3.0, 5.5, 7.0):
        img = np.full((100, 120), 200.0, np.float32) + 0.4 * np.arange(120)[None, :]   # shading
        img[:, int(50 + d):] = 90.0                            # an instrument, its edge at u = 50 + d - 0.5
        arc = surround_arc(img, np.array([[50.0, 50.0]]), rho, 150.0)[0]
        expected = np.arccos((int(50 + d) - 0.5 - 50) / rho) / np.pi
        assert arc == pytest.approx(expected, abs=1.5 / RING_SAMPLES)   # the ring's samples
    assert cut_fraction(5.5, 7.5) == pytest.approx(np.arccos(5.5 / 7.5) / np.pi)
    assert surround_arc(np.full((50, 50), 200, np.uint8), np.array([[2.0, 25.0]]), 8.0, 150.0)[0] == 1.0
