"""The shared options (app/cli/options.py): each value parser's accepted values and the error that
names what is wrong, and the options given reaching the run plan's RunOptions unchanged."""

import argparse

import pytest

from app.cli import build_parser, run_options
from app.cli.options import (
    acquire_s_value,
    float_list,
    free_list,
    gate_value,
    int_list,
    omega_hz_value,
    on_off,
    port_number,
    positive_int,
    seed_value,
)


def test_value_parsers_accept_their_values():
    assert int_list("1, 2,3,") == [1, 2, 3] and float_list("0.05,0.1") == [0.05, 0.1]
    assert on_off("on") is True and on_off("off") is False
    assert seed_value("0") == 0 and seed_value(str(2 ** 32 - 1)) == 2 ** 32 - 1
    assert positive_int("3") == 3 and port_number("65535") == 65535
    assert free_list("mu, d") == ["mu", "d"]
    assert acquire_s_value("off") == "off" and acquire_s_value("6") == 6.0
    assert gate_value("off") == "off" and gate_value("0.99") == 0.99
    assert omega_hz_value("auto") == "auto" and omega_hz_value("1.2") == 1.2


@pytest.mark.parametrize("parse, text, match", [
    (int_list, "1,x", "comma-separated integers"), (float_list, "0.1,-1", "finite and >= 0"),
    (float_list, "nan", "finite and >= 0"), (on_off, "yes", "'on' or 'off'"), (seed_value, "-1", "0 .. 2\\*\\*32"),
    (seed_value, "1.5", "whole number"), (positive_int, "0", ">= 1"), (port_number, "70000", "1..65535"),
    (free_list, " , ", "parameter names"), (acquire_s_value, "0", "duration > 0"),
    (omega_hz_value, "-2", "> 0 Hz"), (omega_hz_value, "fast", "a frequency in Hz or 'auto'"),
])
def test_value_parsers_name_what_is_wrong(parse, text, match):
    with pytest.raises(argparse.ArgumentTypeError, match=match):
        parse(text)


def test_the_options_given_are_the_run_options():
    args = build_parser().parse_args(["run", "in.npz", "--out", "o.npz", "--mu", "800", "--sigma-v", "0.2",
                                      "--gate", "off", "--frame-states", "off", "--omega-hz", "1.1",
                                      "--measurement-markers", "1,2,3", "--horizons", "0.1", "--smooth", "off"])
    opts = run_options(args)
    assert opts.changes == {"mu": 800.0, "sigma_v_mm": 0.2, "gate_probability": "off"}
    assert opts.frame_states is False and opts.omega_hz == 1.1 and opts.measurement_markers == (1, 2, 3)
    assert opts.horizons_s == (0.1,) and opts.smooth is False and opts.params_path is None
    bare = run_options(build_parser().parse_args(["run", "in.npz", "--out", "o.npz"]))
    assert bare.changes == {} and bare.horizons_s is None and bare.frequency is None and bare.seed == 0
