"""The evaluation's metrics: by hand, on a recording against its truth, on tracks from elsewhere."""

import json

import numpy as np
import pytest

from app.cli import main
from app.evaluation.metrics import error_stats
from formats import load_results

from ...conftest import HEART_PHANTOM


def test_error_stats_by_hand():
    pred = np.array([[1.0, 2.0], [3.0, np.nan], [0.0, 0.0]])
    ref = np.zeros((3, 2))
    s = error_stats(pred, ref, np.array([True, True]), np.array([True, True, False]))
    assert (s.mean, s.max, s.n) == (2.0, 3.0, 3) and s.rms == pytest.approx(np.sqrt(14 / 3))
    assert error_stats(pred, ref, np.array([False, False]), np.ones(3, bool)).n == 0


def test_evaluate_a_recording(short_recording, tmp_path, validate_format):
    report = tmp_path / "report"
    assert main(["evaluate", str(short_recording), "--report", str(report), "--skip", "0.5"]) == 0
    for name in ("report.md", "metrics.json", "deflection.png", "error_vs_horizon.png", "error_map.png", "results.npz"):
        assert (report / name).is_file(), name
    validate_format(report / "results.npz")
    m = json.loads((report / "metrics.json").read_text())
    res = load_results(report / "results.npz")
    assert m["reference"] == "truth" and m["held_out"] == int((~res.is_measurement).sum())
    assert max(m["horizons_s"]) >= 0.5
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
