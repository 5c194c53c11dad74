"""Units: the one conversion between a frequency in Hz and an angular frequency in rad/s.

Names carry their unit where a number has one (``_hz``, ``_rad_s``, ``_mm``, ``_s``); a bare
``omega`` is an angular frequency, rad/s (the paper's). These helpers are the conversions the
packages use (the compiled kernel, which numba compiles, writes ``2 * math.pi`` itself).
"""

from __future__ import annotations

import math

__all__ = ["TWO_PI", "hz_to_rad_s", "rad_s_to_hz", "period_s"]

TWO_PI = 2 * math.pi


def hz_to_rad_s(f_hz):
    """Angular frequency (rad/s) of a frequency ``f_hz`` (Hz): a number or an array."""
    return TWO_PI * f_hz


def rad_s_to_hz(omega_rad_s):
    """Frequency (Hz) of an angular frequency ``omega_rad_s`` (rad/s): a number or an array."""
    return omega_rad_s / TWO_PI


def period_s(omega_rad_s):
    """The period (s) of an angular frequency (rad/s)."""
    return TWO_PI / omega_rad_s
