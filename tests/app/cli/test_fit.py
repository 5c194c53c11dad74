"""Identification on the simulator's independent physics (a finite-element membrane), and
``membrane fit`` end to end."""

import json

import numpy as np
import pytest

from app.cli import main
from app.pipeline import make_config
from estimator import ModelParams, run_filter, select_measurement
from estimator.fit.identify import fit
from simulator.simulate import build_scene, run_physics

from ..._cli_data import write_synthetic_tracks as _synthetic_tracks

# the paper's testbed, a stiffer and faster one, a softer, more damped one with another load
VARIANTS = {
    "paper": {},
    "stiff": dict(mu=1500.0, d=0.15, heart_hz=1.0, pressure_amplitude=9.0),
    "soft": dict(mu=600.0, d=0.3, heart_hz=1.2, load_shape=(0.5, -0.2, 0.25, 0.4)),
}


@pytest.mark.slow
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_fitted_parameters_predict_held_out_markers_no_worse_than_the_defaults(variant):
    """FEM deflections at 40 markers, 50 % missing, 0.05 mm noise; fit on 0-8 s, score the held-out
    markers' one-frame predictions on 8-12 s. The fitted tension is also the simulator's, within 10 %."""
    scene = build_scene("paper", seed=0, fem_h_mm=3.0, spin_up_s=3.0, **VARIANTS[variant])
    p = scene.preset
    t = np.arange(int(12 * p.fps)) / p.fps
    fields, _ = run_physics(scene, t, progress=False)
    u = fields @ scene.mesh.interpolation(scene.marker_xy).T.toarray()
    rng = np.random.default_rng(0)
    measured = u + rng.normal(0, 0.05, u.shape)
    measured[rng.uniform(size=u.shape) < 0.5] = np.nan
    meas = select_measurement(u.shape[1], n_measurement=30, seed=0)
    held = np.setdiff1d(np.arange(u.shape[1]), meas)

    def build(m):
        return make_config(scene.marker_xy, scene.frame, meas, m)

    defaults = ModelParams(omega=2 * np.pi * p.heart_hz * 1.05, frequency="fixed", acquire_s=6.0)
    res = fit(defaults, build, t, measured, train_until=8.0, n_design=4, n_local=1, max_evaluations=300)
    scored = t >= 8.0

    def error(model):
        run = run_filter(build(model), t, measured, horizons_s=(1 / p.fps,))
        return np.mean(np.abs(run.ahead_mm[0][scored][:, held] - u[scored][:, held]))

    assert error(res.params) <= error(defaults)
    assert res.values["mu"] == pytest.approx(p.mu, rel=0.10)
    assert res.values["sigma_v_mm"] == pytest.approx(0.05, rel=0.15)
    assert res.values["omega"] == pytest.approx(2 * np.pi * p.heart_hz, rel=0.01)


def test_membrane_fit_writes_params_that_run_reads(tmp_path, capsys):
    _synthetic_tracks(tmp_path / "tracks.npz", F=400)
    out = tmp_path / "fitted.json"
    assert main(["fit", str(tmp_path / "tracks.npz"), "--params-out", str(out), "--free", "mu,sigma_v_mm",
                 "--M", "1", "--N", "0", "--excitation", "modes", "--n-tp", "1", "--frequency", "fixed",
                 "--train-until", "4", "--max-evaluations", "60"]) == 0
    doc = json.loads(out.read_text())
    assert set(doc["fitted"]) == {"mu", "sigma_v_mm"}
    fitted = doc["fitted"]
    assert np.isfinite(doc["log_likelihood"]) and doc["bic"] > doc["aic"]
    assert fitted["mu"]["std_error"] > 0
    assert doc["params"]["M"] == 1 and doc["params"]["mu"] == pytest.approx(fitted["mu"]["value"])
    res = tmp_path / "r.npz"
    assert main(["run", str(tmp_path / "tracks.npz"), "--params", str(out), "--out", str(res)]) == 0
    from formats import load_results
    assert json.loads(load_results(res).params_json)["mu"] == pytest.approx(doc["params"]["mu"])


@pytest.mark.parametrize("content, match", [
    ('{"mu": -3}', "mu must be"),
    ('{"M": 0}', "M must be"),
    ('{"params": {"sigma_v_mm": "small"}}', "sigma_v_mm must be"),
    ('[1, 2]', "expected an object of model parameters"),
])
def test_run_refuses_a_bad_params_file_by_name(tmp_path, capsys, content, match):
    _synthetic_tracks(tmp_path / "tracks.npz", F=50)
    (tmp_path / "bad.json").write_text(content)
    assert main(["run", str(tmp_path / "tracks.npz"), "--params", str(tmp_path / "bad.json"),
                 "--out", str(tmp_path / "r.npz")]) == 2
    err = capsys.readouterr().err
    assert "bad.json" in err and match in err, err
    assert not (tmp_path / "r.npz").exists()
