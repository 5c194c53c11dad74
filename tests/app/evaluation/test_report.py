"""The report: files written, numbers in the markdown computed again here with numpy."""

import json

import cv2
import numpy as np

from app.evaluation.metrics import evaluate
from app.evaluation.report import report_markdown, write_report
from app.pipeline import run_tracks
from estimator import ModelParams

from ...conftest import synthetic_tracks


def test_report_files_and_numbers(tmp_path):
    tracks, _, _, _ = synthetic_tracks(F=400)
    model = ModelParams(M=1, N=0, excitation="modes", omega=2 * np.pi * 0.9, n_tp=1, sigma_w=0.1)
    res = run_tracks(tracks, model, measurement_markers=list(range(8)), horizons_s=(0.05, 0.1)).results
    ev = evaluate(res, skip_s=1.0, baselines=False, methods=("augmented",))
    path = write_report(res, ev, tmp_path / "rep", title="A test")
    names = sorted(p.name for p in (tmp_path / "rep").iterdir())
    assert names == ["consistency.png", "deflection.png", "error_map.png", "error_vs_horizon.png", "metrics.json", "report.md"]
    for png in ("deflection.png", "error_map.png", "error_vs_horizon.png"):
        img = cv2.imread(str(tmp_path / "rep" / png))
        assert img is not None and img.shape[0] > 200
    rows = res.t >= res.t[0] + 1.0
    e = np.abs(res.prior_mm[rows][:, 8:] - res.measured_mm[rows][:, 8:])
    held_mean = np.nanmean(e)
    text = path.read_text()
    assert text.startswith("# A test") and f"| 1.39 | {held_mean:.3f} |" in text
    m = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    assert abs(m["paper_table"]["prior_held_out"]["mean"] - held_mean) < 1e-12
    assert report_markdown(ev, title="A test") == text
