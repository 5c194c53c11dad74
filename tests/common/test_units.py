"""The one Hz <-> rad/s conversion (formats/units.py) against its definition."""

import math

import numpy as np

from common.units import TWO_PI, hz_to_rad_s, period_s, rad_s_to_hz


def test_conversions_are_two_pi_and_round_trip():
    assert TWO_PI == 2 * math.pi
    assert hz_to_rad_s(1.0) == 2 * math.pi and rad_s_to_hz(math.pi) == 0.5
    assert abs(period_s(hz_to_rad_s(0.8)) - 1.25) < 1e-15
    f = np.array([0.25, 0.653, 1.5])
    np.testing.assert_array_equal(hz_to_rad_s(f), 2 * np.pi * f)       # the same floating-point operations
    np.testing.assert_allclose(rad_s_to_hz(hz_to_rad_s(f)), f, rtol=1e-15)
