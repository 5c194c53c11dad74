"""The evaluation's metrics: by hand, on a recording against its truth, on tracks from elsewhere."""

import json

import numpy as np
import pytest

from app.cli import main
from app.evaluation.metrics import consistency, coverage, error_stats
from formats import load_results

from ...conftest import HEART_PHANTOM


def test_error_stats_by_hand():
    pred = np.array([[1.0, 2.0], [3.0, np.nan], [0.0, 0.0]])
    ref = np.zeros((3, 2))
    s = error_stats(pred, ref, np.array([True, True]), np.array([True, True, False]))
    assert (s.mean, s.max, s.n) == (2.0, 3.0, 3) and s.rms == pytest.approx(np.sqrt(14 / 3))
    assert error_stats(pred, ref, np.array([False, False]), np.ones(3, bool)).n == 0


def test_coverage_of_gaussian_errors_is_the_normal_cdf():
    from scipy.stats import norm

    rng = np.random.default_rng(0)
    std = rng.uniform(0.5, 2.0, (4000, 5))
    pred = rng.normal(0.0, std)
    c = coverage(pred, std, np.zeros_like(pred), np.arange(5), np.ones(4000, bool))
    p1, p2 = norm.cdf(1) - norm.cdf(-1), norm.cdf(2) - norm.cdf(-2)
    se = np.sqrt(p1 * (1 - p1) / c.n)
    assert c.n == 20000 and abs(c.within_1sigma - p1) < 4 * se and abs(c.within_2sigma - p2) < 0.01
    # errors of twice the stated std: the coverage of a std half as large
    c2 = coverage(2 * pred, std, np.zeros_like(pred), np.arange(5), np.ones(4000, bool))
    assert abs(c2.within_1sigma - (norm.cdf(0.5) - norm.cdf(-0.5))) < 0.015
    # the measurement noise, when added, widens the interval: sqrt(std^2 + v)
    c3 = coverage(pred, np.zeros_like(std), np.zeros_like(pred), np.arange(5), np.ones(4000, bool),
                  extra_variance=4.0)
    assert c3.within_2sigma == pytest.approx(np.mean(np.abs(pred) <= 4.0))


def test_nis_and_nees_normalisation_by_hand():
    from types import SimpleNamespace

    from scipy.stats import chi2

    F = 3
    res = SimpleNamespace(
        t=np.arange(F) / 10.0, is_measurement=np.array([True, True, False]),
        nis=np.array([4.0, np.nan, 3.0]), used=np.array([[True, True, False], [False, False, False],
                                                         [True, False, False]]),
        prior_mm=np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 1.0], [0.0, 0.0, np.nan]]),
        prior_std_mm=np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 2.0], [1.0, 1.0, 1.0]]))
    c = consistency(res, np.zeros((F, 3)))
    np.testing.assert_allclose(c.nis, [2.0, np.nan, 3.0])
    np.testing.assert_allclose(c.nis_band[0], [chi2.ppf(0.025, 2) / 2, chi2.ppf(0.975, 2) / 2])
    np.testing.assert_allclose(c.nees, [4.0, 0.25, np.nan])


def test_evaluate_a_recording(short_recording, tmp_path, validate_format):
    report = tmp_path / "report"
    assert main(["evaluate", str(short_recording), "--report", str(report), "--skip", "0.5"]) == 0
    for name in ("report.md", "metrics.json", "deflection.png", "error_vs_horizon.png", "error_map.png",
                 "consistency.png", "results.npz"):
        assert (report / name).is_file(), name
    validate_format(report / "results.npz")
    m = json.loads((report / "metrics.json").read_text())
    res = load_results(report / "results.npz")
    assert m["reference"] == "truth" and m["held_out"] == int((~res.is_measurement).sum())
    assert max(m["horizons_s"]) >= 0.5
    # the smoothed reconstruction (all frames) is nearer the truth than the filtered one
    rec = m["reconstruction"]
    assert rec["smoothed_held_out"]["mean"] < rec["filtered_held_out"]["mean"]
    assert 0 <= m["calibration"]["prior_held_out"]["within_1sigma"] <= m["calibration"]["prior_held_out"]["within_2sigma"]
    # per-point methods have nothing at held-out points
    assert m["methods"]["last value"][f"{m['horizons_s'][0]:.4f}"]["held_out"] is None
    assert m["methods"]["estimator (augmented)"][f"{m['horizons_s'][0]:.4f}"]["held_out"]["mean"] is not None
    text = (report / "report.md").read_text()
    assert "| 1.39 |" in text and "n/a" in text
    # evaluating the written results file again, with its truth, gives the same paper numbers
    again = tmp_path / "again"
    assert main(["evaluate", str(report / "results.npz"), "--truth", str(short_recording / "truth.npz"),
                 "--report", str(again), "--skip", "0.5"]) == 0
    m2 = json.loads((again / "metrics.json").read_text())
    assert m2["paper_table"] == m["paper_table"]


def test_evaluate_a_tracks_file(tmp_path):
    """Tracks from elsewhere (here the real phantom): run, then scored against the measurements."""
    if not HEART_PHANTOM.is_file():
        pytest.fail(f"heart-phantom data absent at {HEART_PHANTOM} (set MEMBRANE_SHARED to the shared/ folder)")
    report = tmp_path / "hp"
    assert main(["evaluate", str(HEART_PHANTOM), "--report", str(report), "--M", "1", "--N", "1",
                 "--measurement-markers", "1,2,3", "--omega-hz", "1.49", "--skip", "2"]) == 0
    m = json.loads((report / "metrics.json").read_text())
    assert m["reference"] == "measured" and m["held_out"] == 1 and m["measurement"] == 3
    res = load_results(report / "results.npz")
    # the paper-table mean at the POI, recomputed here from the results file
    rows = res.t >= res.t[0] + 2
    ref = np.nanmean(np.abs(res.prior_mm[rows, 0] - res.measured_mm[rows, 0]))
    assert m["paper_table"]["prior_held_out"]["mean"] == pytest.approx(ref, rel=1e-9)


def test_marker_truth_finds_each_markers_truth_and_its_deflection():
    """Truth markers in a shuffled order, one tracked marker without a truth within 3 mm: the truth
    index of each (the shuffle's inverse, -1 for the stray), its positions and its deflection
    along the frame's normal are the ones the truth was built from."""
    from types import SimpleNamespace

    from app.evaluation.metrics import marker_truth
    from formats import MembraneFrame

    frame = MembraneFrame.from_plane([1.0, 2.0, 300.0], [0.1, 0.0, -1.0], 60.0)
    rng = np.random.default_rng(0)
    xy = rng.uniform(-30, 30, (6, 2))
    u = rng.normal(0, 2, (25, 6))
    order = rng.permutation(6)                                   # truth marker j is our marker order[j]
    truth = SimpleNamespace(membrane_center_mm=frame.center_mm, membrane_normal=frame.normal,
                            membrane_x_axis=frame.x_axis, radius_mm=frame.radius_mm, marker_xy_mm=xy[order],
                            position_mm=frame.to_world(np.broadcast_to(xy[order], (25, 6, 2)), u[:, order]))
    ours = np.vstack([xy, [[45.0, 45.0]]])                       # a seventh marker: no truth near it
    ids, pos, defl = marker_truth(frame, ours, truth)
    np.testing.assert_array_equal(ids[:6], np.argsort(order))
    assert ids[6] == -1 and np.isnan(pos[:, 6]).all() and np.isnan(defl[:, 6]).all()
    np.testing.assert_allclose(defl[:, :6], u, atol=1e-9)
    np.testing.assert_allclose(pos[:, :6], frame.to_world(np.broadcast_to(xy, (25, 6, 2)), u), atol=1e-9)
