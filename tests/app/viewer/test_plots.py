"""The plots' x range (the time axis' span) and y range (app/viewer/plots.py) against closed forms: from the finite values of the lines,
0.5-99.5 % of each, padded by 5 %, the +-2 sigma band left out while a line has data."""

from types import SimpleNamespace

import numpy as np
import pytest

from app.viewer.plots import BAND, set_plot, x_range, y_range

X = np.arange(1001) / 100.0
LINE = np.linspace(-2.0, 2.0, 1001)          # 0.5 % and 99.5 % of 1001 even steps of 0.004: -1.98 and 1.98


def test_the_range_is_the_lines_central_99_percent_padded_by_5_percent():
    lo, hi = y_range([X, LINE])
    assert (lo, hi) == pytest.approx((-1.98 - 0.05 * 3.96, 1.98 + 0.05 * 3.96))


def test_nan_is_ignored_and_nothing_at_all_gives_a_unit_range():
    with_gaps = LINE.copy()
    with_gaps[::3] = np.nan                   # every third value missing: the extremes still there
    assert y_range([X, with_gaps]) == pytest.approx(y_range([X, LINE]), abs=0.02)
    assert y_range([X, np.full(X.size, np.nan)]) == (-1.0, 1.0)


def test_the_sigma_band_is_left_out_while_a_line_has_data():
    huge = np.full(X.size, 40.0)              # an acquisition's prior band of tens of mm
    data = [X, LINE, -huge, huge]
    assert BAND == (2, 3)
    assert y_range(data, BAND) == pytest.approx(y_range([X, LINE]))
    nothing = np.full(X.size, np.nan)
    lo, hi = y_range([X, nothing, -huge, huge], BAND)          # only the band: ranged on it
    assert (lo, hi) == pytest.approx((-40.0 - 4.0, 40.0 + 4.0))


def test_a_flat_line_gets_a_range_around_it():
    lo, hi = y_range([X, np.full(X.size, 3.0)])
    assert lo < 3.0 < hi and (lo, hi) == pytest.approx((3.0 - 0.15, 3.0 + 0.15))


def test_set_plot_sends_the_scales_only_when_the_range_moved():
    handle = SimpleNamespace(scales=None, data=None)
    set_plot(handle, [X, LINE])
    first = handle.scales
    assert first["y"]["range"] == pytest.approx(y_range([X, LINE]))
    set_plot(handle, [X, LINE * (1 + 1e-9)])                  # the same range: the scales object is kept
    assert handle.scales is first and handle.data[1][0] == pytest.approx(-2.0)
    set_plot(handle, [X, 2 * LINE])
    assert handle.scales is not first and handle.scales["y"]["range"] == pytest.approx(y_range([X, 2 * LINE]))


def test_the_x_range_is_the_time_axis_span():
    assert x_range([X, LINE]) == (0.0, 10.0)
    t = X.copy()
    t[:5] = np.nan                                            # unknown times are left out
    assert x_range([t, LINE]) == (0.05, 10.0)
    assert x_range([np.array([2.0]), np.array([1.0])]) == (1.5, 2.5)   # one frame: a second around it
    assert x_range([np.array([np.nan]), np.array([1.0])]) == (0.0, 1.0)


def test_set_plot_sends_the_scales_when_the_time_span_moved():
    handle = SimpleNamespace(scales=None, data=None)
    set_plot(handle, [X, LINE])
    first = handle.scales
    assert first["x"]["range"] == (0.0, 10.0) and first["x"]["time"] is False
    set_plot(handle, [X[:501], LINE[:501]])                   # another recording, 5 s long
    assert handle.scales is not first and handle.scales["x"]["range"] == (0.0, 5.0)
