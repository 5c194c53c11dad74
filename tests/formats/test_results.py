"""Results files: the spec's arrays, the optional ones, round trips through numpy, clear errors."""

import json

import numpy as np
import pytest

from formats import FormatError, MembraneFrame, Results, load_results, save_results


def _results(F=6, M=4, H=2, **optional):
    rng = np.random.default_rng(0)
    frame = MembraneFrame.from_plane([1.0, 2.0, 300.0], [0.1, 0.0, -1.0], 60.0)
    xy = rng.uniform(-30, 30, (M, 2))
    a = lambda *s: rng.normal(size=s)  # noqa: E731
    return Results(t=np.arange(F) / 72, frame=frame, marker_xy_mm=xy, marker_rest_mm=frame.to_world(xy),
                   is_measurement=np.array([True, True, False, True]), measured_mm=a(F, M), prior_mm=a(F, M),
                   posterior_mm=a(F, M), prior_std_mm=np.abs(a(F, M)), horizons_s=np.array([0.05, 0.1]),
                   ahead_mm=a(H, F, M), **optional)


def test_round_trip_and_validator(tmp_path, validate_format):
    res = _results(log_likelihood=np.arange(6.0), rejected=np.zeros((6, 4), bool), omega_hz=np.full((6, 1), 0.65),
                   params_json=json.dumps({"M": 2}))
    save_results(tmp_path / "r.npz", res)
    validate_format(tmp_path / "r.npz")
    z = np.load(tmp_path / "r.npz")                      # numpy alone reads it
    np.testing.assert_array_equal(z["prior_mm"], res.prior_mm)
    assert z["is_measurement"].dtype == bool and json.loads(str(z["params_json"])) == {"M": 2}
    back = load_results(tmp_path / "r.npz")
    np.testing.assert_array_equal(back.ahead_mm, res.ahead_mm)
    np.testing.assert_array_equal(back.omega_hz, res.omega_hz)
    assert back.params() == {"M": 2} and back.smoothed_mm is None and back.extra == {}


def test_extra_arrays_are_kept(tmp_path):
    res = _results()
    res.extra["from_elsewhere"] = np.arange(3)
    save_results(tmp_path / "r.npz", res)
    assert load_results(tmp_path / "r.npz").extra["from_elsewhere"].tolist() == [0, 1, 2]


def test_an_older_file_with_config_json(tmp_path):
    res = _results()
    res.extra["config_json"] = np.array(json.dumps({"mu": 3.0}))
    save_results(tmp_path / "r.npz", res)
    assert load_results(tmp_path / "r.npz").params() == {"mu": 3.0}


@pytest.mark.parametrize("change, match", [
    (lambda a: a.pop("prior_mm"), "'prior_mm' missing"),
    (lambda a: a.update(prior_mm=np.zeros((6, 5))), "inconsistent"),
    (lambda a: a.update(ahead_mm=np.zeros((2, 6))), "'ahead_mm' has shape"),
    (lambda a: a.update(is_measurement=np.ones(4)), "'is_measurement' must be bool"),
    (lambda a: a.pop("membrane_normal"), "frame incomplete"),
    (lambda a: a.update(omega_hz=np.zeros((5, 1))), "'omega_hz' has shape"),
])
def test_broken_results_name_the_array(tmp_path, change, match):
    arrays = _results().arrays()
    change(arrays)
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(FormatError, match=match):
        load_results(tmp_path / "bad.npz")


def test_writing_checks_shapes_and_leaves_the_old_file(tmp_path):
    path = tmp_path / "r.npz"
    save_results(path, _results())
    before = path.read_bytes()
    bad = _results()
    bad.prior_mm = np.zeros((3, 4))
    with pytest.raises(FormatError, match="prior_mm"):
        save_results(path, bad)
    assert path.read_bytes() == before
