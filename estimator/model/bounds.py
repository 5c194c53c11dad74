"""The bounds and checks of the model's parameters (:class:`estimator.ModelParams`): what each
field may hold, and the limits beyond which the filter's arithmetic or memory fails. A
:class:`~estimator.ModelParams` is checked (and its numbers normalised) when it is made."""

from __future__ import annotations

import math
from typing import Literal, get_args

import numpy as np

from common.units import hz_to_rad_s, period_s, rad_s_to_hz

__all__ = ["Method", "FrequencyMode", "ExcitationShape", "OnDivergence", "METHODS", "FREQUENCY_MODES",
           "EXCITATION_SHAPES", "ON_DIVERGENCE", "MAX_VALUE", "MAX_ORDER", "MAX_STATES", "MAX_GAP_S", "is_number",
           "check_params", "CARDIAC_BAND_HZ", "RESPIRATORY_BAND_HZ"]

#: The modes of the model, as types (checked once, where a :class:`~estimator.ModelParams` is made).
Method = Literal["setpoint", "augmented"]
FrequencyMode = Literal["fixed", "track"]
ExcitationShape = Literal["uniform", "modes"]
OnDivergence = Literal["warn", "reset", "stop"]
METHODS = get_args(Method)
FREQUENCY_MODES = get_args(FrequencyMode)
ON_DIVERGENCE = get_args(OnDivergence)

#: Where a heartbeat's fundamental can lie (36 to 210 beats per minute), Hz.
CARDIAC_BAND_HZ = (0.6, 3.5)
#: Where breathing's fundamental can lie (6 to 36 breaths per minute), Hz.
RESPIRATORY_BAND_HZ = (0.1, 0.6)


def is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(v)


#: The spatial excitation functions (:func:`estimator.model.modes.excitation_shapes`).
EXCITATION_SHAPES = get_args(ExcitationShape)
#: Largest values of the model's numbers: beyond them squares and products in the filter
#: (variances, ``mu k^2``, force noise ``sigma_w mu k^2``) leave float64's range or lose all
#: precision; nothing physical is near them (mm and s units).
MAX_VALUE = dict(mu=1e12, rho=1e12, omega=hz_to_rad_s(1e4), initial_std_mm=1e6, d=1e12, sigma_w=1e9, sigma_v_mm=1e6,
                 sigma_theta=1e9, sigma_omega=1e4, sigma_omega_rate=1e4, omega_std=1e4, sigma_static=1e6)
#: Largest model orders.
MAX_ORDER = dict(M=12, N=12, n_te=100, n_tp=40, n_tr=20, n_sb=8)
#: The longest pause a run may step across as a frame (a day), s: longer ones always start afresh.
MAX_GAP_S = 86400.0
#: Largest filter state (dense covariance: 800 states are 5 MB and about 1 GFLOP a frame).
MAX_STATES = 800


def check_params(p, set_) -> None:
    """Check every field of the model parameters ``p``; a ValueError naming the first that is
    wrong. ``set_(name, value)`` stores a normalised value (a float, an int, a bool)."""
    for name in ("mu", "rho", "omega", "initial_std_mm"):
        v = getattr(p, name)
        if not (is_number(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if v > MAX_VALUE[name]:
            if name == "omega":                  # said in the unit the user gives it in
                raise ValueError(f"the cardiac frequency {rad_s_to_hz(v):g} Hz (omega = {v:g} rad/s) is beyond "
                                 f"{rad_s_to_hz(MAX_VALUE[name]):g} Hz, where the model's arithmetic no longer stays "
                                 "finite")
            raise ValueError(f"{name} = {v!r} is beyond {MAX_VALUE[name]:g}, where the model's arithmetic (its "
                             "squares and products) no longer stays finite")
        set_(name, float(v))
    for name in ("d", "sigma_w", "sigma_v_mm", "sigma_theta"):
        v = getattr(p, name)
        if not (is_number(v) and v >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if v > MAX_VALUE[name]:
            raise ValueError(f"{name} = {v!r} is beyond {MAX_VALUE[name]:g}, where the model's arithmetic (its "
                             "variances and their products) no longer stays finite")
        set_(name, float(v))
    if p.sigma_v_mm == 0:
        raise ValueError("sigma_v_mm must be > 0 (a zero measurement noise makes S singular)")
    for name, low in (("M", 1), ("N", 0), ("n_te", 1), ("n_tp", 0), ("n_tr", 0), ("n_sb", 0)):
        v = getattr(p, name)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")
        if v > MAX_ORDER[name]:
            raise ValueError(f"{name} = {v} is beyond the largest supported {MAX_ORDER[name]}")
        set_(name, int(v))
    n = 2 * p.n_ef + 2 * p.n_te * (p.n_tp + p.n_tr + 2 * p.n_tp * p.n_sb)
    if n > MAX_STATES:
        raise ValueError(f"M = {p.M}, N = {p.N}, n_te = {p.n_te}, n_tp = {p.n_tp}, n_tr = {p.n_tr}, "
                         f"n_sb = {p.n_sb} make a filter of about {n} states: its covariance alone is "
                         f"{n * n * 8 / 1e6:.0f} MB and each frame costs about {2 * n ** 3 / 1e9:.1f} GFLOP "
                         f"(the limit is {MAX_STATES} states); lower the orders")
    if p.excitation not in EXCITATION_SHAPES:
        raise ValueError(f"excitation must be one of {EXCITATION_SHAPES}, got {p.excitation!r}")
    if p.method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {p.method!r}")
    if p.window_s is not None:
        period = period_s(p.omega)
        if not (is_number(p.window_s) and p.window_s >= period * (1 - 1e-9)):
            raise ValueError(
                f"window_s={p.window_s!r} must be at least one period 2 pi / omega = {period:.4g} s"
            )
    if not (is_number(p.setpoint_warmup_periods) and p.setpoint_warmup_periods >= 0):
        raise ValueError(f"setpoint_warmup_periods must be >= 0, got {p.setpoint_warmup_periods!r}")
    g = p.gate_probability
    if g is not None and not (is_number(g) and 0.5 <= g < 1):
        if is_number(g) and g >= 1:
            raise ValueError(f"gate_probability must be below 1, got {g!r}: a gate at probability 1 would accept "
                             "every measurement; to have no gate, give 'off' (None)")
        raise ValueError(f"gate_probability must be in [0.5, 1) or None, got {g!r}"
                         + (" (a gate below 0.5 would reject most measurements that agree with the model)"
                            if is_number(g) else ""))
    if p.frequency not in FREQUENCY_MODES:
        raise ValueError(f"frequency must be one of {FREQUENCY_MODES}, got {p.frequency!r}")
    if p.omega_resp is not None:
        if not (is_number(p.omega_resp) and p.omega_resp > 0):
            raise ValueError(f"omega_resp must be a finite number > 0 or None, got {p.omega_resp!r}")
        set_("omega_resp", float(p.omega_resp))
    for name in ("rest_offsets", "frame_states", "identify_mu"):
        if not isinstance(getattr(p, name), (bool, np.bool_)):
            raise ValueError(f"{name} must be true or false, got {getattr(p, name)!r}")
        set_(name, bool(getattr(p, name)))
    if not (is_number(p.static_std_mm) and p.static_std_mm > 0):
        raise ValueError(f"static_std_mm must be a finite number > 0, got {p.static_std_mm!r}")
    for name in ("sigma_omega", "sigma_omega_rate", "omega_std", "sigma_static"):
        v = getattr(p, name)
        if not (is_number(v) and v >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if v > MAX_VALUE[name]:
            raise ValueError(f"{name} = {v!r} is beyond {MAX_VALUE[name]:g}, where the model's arithmetic no "
                             "longer stays finite")
        set_(name, float(v))
    if p.on_divergence not in ON_DIVERGENCE:
        raise ValueError(f"on_divergence must be one of {ON_DIVERGENCE}, got {p.on_divergence!r}")
    if not (is_number(p.max_gap_s) and 0 < p.max_gap_s <= MAX_GAP_S):
        raise ValueError(f"max_gap_s must be a number of seconds > 0 and at most {MAX_GAP_S:g} (a day), got "
                         f"{p.max_gap_s!r}")
    if not (is_number(p.omega_bin) and 1e-5 <= p.omega_bin <= 0.1):
        raise ValueError(f"omega_bin must be a relative width in [1e-5, 0.1], got {p.omega_bin!r}")
    if p.radius_margin is not None:
        if not (is_number(p.radius_margin) and p.radius_margin > 1):
            raise ValueError(f"radius_margin must be a number > 1 (markers inside the rim) or None, got "
                             f"{p.radius_margin!r}")
        set_("radius_margin", float(p.radius_margin))
    if p.acquire_s is not None:
        if not (is_number(p.acquire_s) and p.acquire_s > 0):
            raise ValueError(f"acquire_s must be a number of seconds > 0 or None, got {p.acquire_s!r}")
        set_("acquire_s", float(p.acquire_s))
    if p.respiratory and p.omega_resp is None and p.acquire_s is None:
        raise ValueError("n_tr > 0 or n_sb > 0 needs the respiratory fundamental: give omega_resp "
                         "(--omega-resp-hz) or acquire it from the measurements (acquire_s)")
    if p.method == "setpoint" and (p.respiratory or p.frequency != "fixed" or p.acquire_s is not None
                                      or p.rest_offsets or p.frame_states):
        raise ValueError("the setpoint method supports one Fourier series at a fixed, given frequency and no "
                         "static states: use method='augmented' for a respiratory series, tracked frequencies, "
                         "rest offsets or a residual frame")
