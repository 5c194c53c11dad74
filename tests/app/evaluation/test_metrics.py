"""The evaluation's metrics: by hand, on a recording against its truth, on tracks from elsewhere."""

import json

import numpy as np
import pytest

from app.cli import main
from app.evaluation.metrics import consistency
from formats import load_results

from ...conftest import HEART_PHANTOM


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
