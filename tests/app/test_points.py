"""The point model through the commands (app.points): fit, run and evaluate on real heart tracks."""

import json

import numpy as np
import pytest

from app.cli import main
from app.pipeline import run_tracks
from estimator import ModelParams
from formats import load_results

from ..conftest import HEART_PHANTOM, synthetic_tracks


def _ar20(S, tr, end, h, p=20):
    """Per-coordinate AR(20) fitted by least squares on the training span, iterated h steps."""
    out = np.zeros((end - tr, S.shape[1]))
    for j in range(S.shape[1]):
        y = S[:tr, j]
        A = np.column_stack([y[p - i - 1:tr - i - 1] for i in range(p)] + [np.ones(tr - p)])
        c, *_ = np.linalg.lstsq(A, y[p:], rcond=None)
        for i, k in enumerate(range(tr, end)):
            hist = list(S[k - h - p + 1:k - h + 1, j])
            for _ in range(h):
                hist.append(float(np.dot(c[:p], hist[::-1][:p]) + c[p]))
            out[i, j] = hist[-1]
    return out


@pytest.mark.slow
def test_fit_then_run_on_the_heart_phantom_beats_per_point_ar(tmp_path, validate_format, capsys):
    params, out = tmp_path / "hp.json", tmp_path / "hp.npz"
    assert main(["fit", str(HEART_PHANTOM), "--params-out", str(params), "--train-until", "24",
                 "--measurement-markers", "1,2,3", "--max-evaluations", "40"]) == 0
    doc = json.loads(params.read_text())
    assert doc["params"]["kind"] == "points" and doc["objective"] == "ahead"
    assert "point model" in capsys.readouterr().out
    assert main(["run", str(HEART_PHANTOM), "--params", str(params), "--out", str(out),
                 "--horizons", "0.04,0.4"]) == 0
    res = load_results(out)
    X = np.load(HEART_PHANTOM)["position_mm"]
    assert res.position_ahead_mm.shape == (2, 750, 4, 3) and res.position_prior_cov_mm2.shape == (750, 4, 3, 3)
    assert res.is_measurement.tolist() == [False, True, True, True] and res.locked[-1] and not res.locked[0]
    S = X.reshape(750, -1)
    for i, h in enumerate((1, 10)):
        ar = _ar20(S, 600, 750, h).reshape(-1, 4, 3)[:, 1:]
        e_ar = np.sqrt(((ar - X[600:, 1:]) ** 2).sum(-1).mean())
        e_model = np.sqrt(((res.position_ahead_mm[i, 600:, 1:] - X[600:, 1:]) ** 2).sum(-1).mean())
        assert e_model < e_ar, (h, e_model, e_ar)
    # the deflections are the 3-D predictions projected on the results' normal
    n = res.frame.normal
    np.testing.assert_allclose(res.prior_mm, (res.position_prior_mm - res.frame.center_mm) @ n, atol=1e-9)
    # the reported sigma is honest on the held-out span (the measured positions as reference, which
    # the filter sees only after predicting them): about 68 % of the one-frame and 0.4 s errors
    # along the normal within it (the model's own sigma held them all: 1.67 mm on 0.06 mm errors)
    test = np.arange(750) >= 600
    for pred, sd in ((res.prior_mm, res.prior_std_mm), (res.ahead_mm[1], res.ahead_std_mm[1])):
        z = (np.abs(pred - res.measured_mm) / sd)[test][:, 1:]
        z = z[np.isfinite(z)]
        assert 0.55 < np.mean(z <= 1) < 0.8 and np.mean(z <= 2) > 0.85, (np.mean(z <= 1), np.mean(z <= 2))
    np.testing.assert_allclose(np.einsum("i,fmij,j->fm", n, res.position_prior_cov_mm2, n), res.prior_std_mm ** 2,
                               rtol=1e-9)
    validate_format(out)


def test_point_params_refuse_membrane_options_and_recordings(tmp_path, capsys):
    from estimator.points.model import PointModel

    m = PointModel(dt_s=0.04, t0_s=0.0, f_cardiac_hz=1.0, f_resp_hz=None, n_tp=1, n_tr=0, n_sb=0,
                   measurement=(0, 1, 2), mean_mm=np.zeros(12), basis=np.eye(12)[:, :2], residual_var_mm2=np.zeros(12),
                   ar=np.zeros((2, 1)), sigma_ar_mm=np.ones(2), state0=np.zeros((2, 3)), sigma_theta=0.1,
                   sigma_level=0.1, sigma_v_mm=0.1)
    params = tmp_path / "p.json"
    params.write_text(json.dumps({"params": m.to_dict()}))
    assert main(["run", str(HEART_PHANTOM), "--params", str(params), "--out", str(tmp_path / "r.npz"),
                 "--M", "2", "--measurement-markers", "2,1,0"]) == 0
    assert "--M: options of the membrane model, not used" in capsys.readouterr().err
    assert main(["run", str(HEART_PHANTOM), "--params", str(params), "--out", str(tmp_path / "r.npz"),
                 "--measurement-markers", "1,2,3"]) == 2
    assert "cannot change them" in capsys.readouterr().err
    rec = tmp_path / "rec"
    rec.mkdir()
    assert main(["run", str(rec), "--params", str(params), "--out", str(tmp_path / "r.npz")]) == 2
    assert "runs on tracks files" in capsys.readouterr().err
    report = tmp_path / "rep"
    assert main(["evaluate", str(HEART_PHANTOM), "--params", str(params), "--report", str(report)]) == 0
    res = load_results(report / "results.npz")
    metrics = json.loads((report / "metrics.json").read_text())
    X = np.load(HEART_PHANTOM)["position_mm"]
    rows = res.t >= res.t[0] + 3.0                           # evaluate's default start-up, not scored
    meas = res.is_measurement
    d = np.linalg.norm(res.position_prior_mm[rows][:, meas] - X[rows][:, meas], axis=-1)
    got = metrics["positions"]["prior"]["measurement"]
    assert metrics["position_reference"] == "measured"
    np.testing.assert_allclose([got["mean"], got["rms"]], [d.mean(), np.sqrt((d ** 2).mean())], rtol=1e-12)


def test_membrane_runs_write_positions_along_the_normal():
    """A membrane-model run's 3-D positions: the rest point moved along the normal by the
    deflection (closed form), the covariance the deflection's variance along the normal."""
    tracks, frame, xy, u = synthetic_tracks(F=300)
    res = run_tracks(tracks, ModelParams(M=1, N=0, n_tp=2, excitation="uniform"), n_measurement=12,
                     horizons_s=(0.1,), smooth=False).results
    rest = frame.to_world(res.marker_xy_mm)
    np.testing.assert_allclose(res.position_prior_mm, rest + res.prior_mm[..., None] * frame.normal, atol=1e-9)
    np.testing.assert_allclose(res.position_ahead_mm[0], rest + res.ahead_mm[0][..., None] * frame.normal,
                               atol=1e-9, equal_nan=True)
    var_n = np.einsum("i,fmij,j->fm", frame.normal, res.position_prior_cov_mm2, frame.normal)
    np.testing.assert_allclose(var_n, res.prior_std_mm ** 2, rtol=1e-9, atol=1e-12)
    # a frequency given: locked after two of its periods (the oscillators are learnt from the start)
    f = res.omega_hz[0, 0]
    np.testing.assert_array_equal(res.locked, res.t >= res.t[0] + 2.0 / f)
