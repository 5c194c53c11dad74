"""Evaluation: baselines against straightforward reference implementations, reports on a run."""

import json

import numpy as np
import pytest

from app.baselines import autoregressive, fourier, last_value, mean_value
from app.cli import main
from app.evaluate import error_stats
from estimator import fourier_design
from vision.formats import load_results

from ..conftest import HEART_PHANTOM


def _series(F=300, M=3, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(F) / 50.0
    x = np.stack([2 * np.sin(2 * np.pi * 1.1 * t + p) + 0.5 * np.cos(4 * np.pi * 1.1 * t) for p in (0, 1, 2)], 1)
    x = x + rng.normal(0, 0.05, x.shape)
    x[rng.uniform(size=x.shape) < 0.3] = np.nan  # gaps, as occlusions leave them
    return t, x


def test_last_and_mean_value_against_loops():
    t, x = _series()
    h = (0.02, 0.1)
    lv, mv = last_value(t, x, h), mean_value(t, x, h)
    for hi, lead in enumerate(h):
        for k in range(0, 300, 7):
            for m in range(3):
                past = [i for i in range(300) if t[i] <= t[k] - lead + 1e-9 and np.isfinite(x[i, m])]
                ref_lv = x[past[-1], m] if past else np.nan
                ref_mv = np.mean(x[past, m]) if past else np.nan
                np.testing.assert_allclose(lv[hi, k, m], ref_lv, equal_nan=True)
                np.testing.assert_allclose(mv[hi, k, m], ref_mv, equal_nan=True, rtol=1e-9)


def test_fourier_baseline_against_lstsq():
    t, x = _series()
    omega, n_h, periods = 2 * np.pi * 1.1, 2, 2.0
    pred = fourier(t, x, (0.1,), omega=omega, n_harmonics=n_h, window_periods=periods, ridge=0.0)
    window = periods * 2 * np.pi / omega
    for k in (150, 222, 299):
        j = np.searchsorted(t, t[k] - 0.1 + 1e-9, side="right") - 1
        m = 1
        last = np.flatnonzero((t <= t[j]) & np.isfinite(x[:, m]))[-1]   # the window ends at the newest sample
        sel = np.flatnonzero((t <= t[last]) & (t >= t[last] - window) & np.isfinite(x[:, m]))
        theta = np.linalg.lstsq(fourier_design(t[sel], n_h, omega), x[sel, m], rcond=None)[0]
        assert pred[0, k, m] == pytest.approx(fourier_design(t[k], n_h, omega)[0] @ theta, abs=1e-7)


def test_autoregressive_baseline_predicts_an_ar2_process():
    # x_k = 1.6 x_k-1 - 0.8 x_k-2 + e: the 1-step prediction error approaches the noise level
    rng = np.random.default_rng(3)
    n = 1500
    x = np.zeros(n)
    for k in range(2, n):
        x[k] = 1.6 * x[k - 1] - 0.8 * x[k - 2] + rng.normal(0, 0.1)
    t = np.arange(n) / 100.0
    pred = autoregressive(t, x[:, None], (0.01,), order=2, window=400, ridge=0.0)
    e = (pred[0, 500:, 0] - x[500:])
    assert np.sqrt(np.nanmean(e**2)) < 0.11
    ideal = 1.6 * x[499:-1] - 0.8 * x[498:-2]
    np.testing.assert_allclose(pred[0, 500:, 0], ideal, atol=0.05)


def test_error_stats_by_hand():
    pred = np.array([[1.0, 2.0], [3.0, np.nan], [0.0, 0.0]])
    ref = np.zeros((3, 2))
    s = error_stats(pred, ref, np.array([True, True]), np.array([True, True, False]))
    assert s == {"mean": 2.0, "max": 3.0, "rms": pytest.approx(np.sqrt(14 / 3)), "n": 3}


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


def test_heart_phantom_evaluation():
    if not HEART_PHANTOM.is_file():
        pytest.fail(f"heart-phantom data absent at {HEART_PHANTOM} (set MEMBRANE_SHARED to the shared/ folder)")
    from app.heart import evaluate_heart_phantom, format_heart_report

    res = evaluate_heart_phantom(HEART_PHANTOM)
    assert 1.3 < res["omega_hz"] < 1.7  # about 90 beats per minute at the assumed 25 Hz
    for table in ("prediction", "reconstruction"):
        for name, scores in res[table].items():
            assert all(s["mae"] is not None and np.isfinite(s["mae"]) for s in scores), (table, name)
    # the last-value baseline at one step is the mean absolute first difference (independent check)
    from vision.formats import load_tracks
    from app.pipeline import marker_geometry

    _, _, u = marker_geometry(load_tracks(HEART_PHANTOM))
    ref = np.mean(np.abs(np.diff(u[599:], axis=0)))
    assert res["prediction"]["last value"][0]["mae"] == pytest.approx(ref, rel=1e-9)
    assert "POI" in format_heart_report(res)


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
