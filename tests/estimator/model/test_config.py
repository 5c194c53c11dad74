"""The configuration: validation that names the field, the measurement-selection policy, JSON."""

import json
from dataclasses import fields

import numpy as np
import pytest

from estimator import (
    PAPER_N_MEASUREMENT,
    MembraneConfig,
    MembraneEstimator,
    ModelParams,
    choose_measurement_markers,
    preset,
    select_measurement,
)


def _markers(n, a=60.0, seed=0):
    rng = np.random.default_rng(seed)
    return a * np.sqrt(rng.uniform(0.01, 0.85, n)), rng.uniform(-np.pi, np.pi, n)


def _paper(n=40, n_meas=30, **kw):
    r, phi = _markers(n)
    return preset("paper", marker_r_mm=r, marker_phi=phi, measurement=choose_measurement_markers(n, n_meas, 0), **kw)


def test_bad_markers_name_themselves():
    with pytest.raises(ValueError, match=r"markers \[1\].*outside"):
        MembraneConfig(marker_r_mm=[10.0, 60.0], marker_phi=[0.0, 1.0], M=1, N=0)
    with pytest.raises(ValueError, match="marker_phi has 1"):
        MembraneConfig(marker_r_mm=[10.0, 20.0], marker_phi=[0.0])
    with pytest.raises(ValueError, match="measurement: indices"):
        MembraneConfig(marker_r_mm=[10.0, 20.0], marker_phi=[0.0, 1.0], measurement=[0, 2])


def test_too_few_collocation_points_is_found_before_any_matrix():
    """Too few collocation points, and orders no filter could hold (M = N = 300 has 180,300
    eigenfunctions), are refused in the config, at once."""
    with pytest.raises(ValueError, match="at least 21 collocation points"):
        _paper(n=40, n_meas=12)
    with pytest.raises(ValueError, match="M = 300 is beyond the largest supported 12"):
        _paper(M=300, N=300)
    with pytest.raises(ValueError, match="needs at least 200 collocation points"):
        _paper(M=8, N=12)


def test_model_params_are_the_config_fields_and_the_preset():
    """The config has every model field, the paper preset is the defaults with the paper's N = 3,
    and the JSON round-trips."""
    cfg = _paper(mu=1234.0, n_tp=3)
    model = cfg.model()
    assert isinstance(model, ModelParams) and not isinstance(model, MembraneConfig)
    assert {f.name for f in fields(ModelParams)} <= {f.name for f in fields(MembraneConfig)}
    assert model.mu == 1234.0 and model.n_tp == 3 and model.M == 3 and model.rho == 0.08
    assert ModelParams.from_mapping(json.loads(cfg.to_json())) == model
    again = MembraneConfig.from_model(model, marker_r_mm=cfg.marker_r_mm, marker_phi=cfg.marker_phi,
                                      measurement=cfg.measurement)
    assert again == cfg
    paper = preset("paper", marker_r_mm=[10.0] * 30, marker_phi=np.linspace(0, 6, 30))
    assert paper.model() == ModelParams(N=3) and ModelParams().N == 1
    assert ModelParams().omega == pytest.approx(2 * np.pi * 0.653) and ModelParams().mu == 950.0


def test_model_params_from_a_mapping_name_what_is_wrong():
    with pytest.raises(ValueError, match=r"fitted.json: unknown model parameters \['tension'\]"):
        ModelParams.from_mapping({"tension": 3.0}, source="fitted.json")
    with pytest.raises(ValueError, match="fitted.json: mu must be"):
        ModelParams.from_mapping({"mu": -3.0}, source="fitted.json")
    with pytest.raises(ValueError, match="expected an object"):
        ModelParams.from_mapping([1, 2], source="fitted.json")


def test_measurement_selection_policy():
    """Explicit markers, a random choice, the default (the paper's 30 or all), and clear errors."""
    assert select_measurement(5, markers=[3, 1]) == (3, 1)
    chosen = select_measurement(40, n_measurement=12, seed=4)
    assert len(chosen) == 12 and len(set(chosen)) == 12 and list(chosen) == sorted(chosen)
    assert chosen == select_measurement(40, n_measurement=12, seed=4)           # reproducible by seed
    assert len(select_measurement(40)) == PAPER_N_MEASUREMENT == 30
    assert select_measurement(4) == (0, 1, 2, 3)
    with pytest.raises(ValueError, match="not both"):
        select_measurement(40, markers=[1, 2], n_measurement=2)
    with pytest.raises(ValueError, match=r"\[99\] do not exist"):
        select_measurement(40, markers=[1, 99])
    with pytest.raises(ValueError, match="41 measurement points asked for"):
        select_measurement(40, n_measurement=41)
    with pytest.raises(ValueError, match="repeat"):
        select_measurement(40, markers=[1, 1])


def test_a_valid_config_builds_an_estimator():
    est = MembraneEstimator(_paper())
    assert est.n_ef == 21 and est.P.shape == (53, 53)  # 2 x 21 modal states and 11 oscillator states
