"""Order selection (estimator/orders.py) on data drawn from the estimator's own model of a known
order (estimator/simulate.py): the reference is the order the data were drawn with."""

import numpy as np
import pytest

from estimator import MembraneConfig, ModelParams
from estimator.fit.orders import default_orders, select_order
from estimator.model.simulate import sample_model


def _drawn(M, N, n_tp, seed=0, F=1440, n=24):
    rng = np.random.default_rng(seed)
    r = 60 * np.sqrt(rng.uniform(0.02, 0.8, n))
    phi = rng.uniform(-np.pi, np.pi, n)
    truth = ModelParams(M=M, N=N, n_tp=n_tp, n_te=1, frequency="fixed", acquire_s=None, omega=2 * np.pi * 1.1,
                        sigma_v_mm=0.05)

    def build(m):
        return MembraneConfig.from_model(m, marker_r_mm=r, marker_phi=phi, radius_mm=60.0, measurement=tuple(range(n)))

    t = np.arange(F) / 72
    measured, _ = sample_model(build(truth), t, rng=rng, missing=0.3)
    return truth, build, t, measured


@pytest.mark.parametrize("workers", [1, 2])
def test_bic_chooses_the_order_the_data_were_drawn_with_and_lists_what_cannot_be_built(workers):
    """Also with the candidates fitted in two processes: the same fits (each candidate's)."""
    truth, build, t, measured = _drawn(M=2, N=1, n_tp=3)
    candidates = [dict(M=1, N=0), dict(M=2, N=1), dict(M=9, N=9)]       # too few, the truth, unbuildable
    calls = []
    sel = select_order(truth.replace(M=1, N=0), build, t, measured, candidates=candidates, train_until=15.0,
                       free=("sigma_w",), n_design=2, n_local=1, max_evaluations=30, workers=workers,
                       progress=lambda done, total: calls.append((done, total)))
    assert calls[0] == (0, 3) and calls[-1] == (3, 3)
    if workers == 2:     # each candidate's fit is the one a single process makes, to the bit
        one = select_order(truth.replace(M=1, N=0), build, t, measured, candidates=candidates, train_until=15.0,
                           free=("sigma_w",), n_design=2, n_local=1, max_evaluations=30)
        assert [(c.changes, c.bic) for c in sel.candidates] == [(c.changes, c.bic) for c in one.candidates]
    assert sel.chosen.changes == dict(M=2, N=1)
    assert [c.changes for c in sel.candidates][-1] == dict(M=9, N=9)      # sorted by BIC: the unbuildable last
    failed = sel.candidates[-1]
    assert failed.fit is None and "collocation" in failed.error and failed.bic == np.inf
    assert sel.candidates[0].bic < sel.candidates[1].bic
    doc = sel.to_json()
    assert doc["chosen"] == dict(M=2, N=1) and doc["candidates"][-1]["bic"] is None


def test_the_default_candidates_cover_modes_harmonics_shapes_and_breathing_only_when_it_breathes():
    base = ModelParams()
    orders = default_orders(base)
    assert dict(M=1, N=0) in orders and dict(n_tp=5) in orders and dict(n_te=1, excitation="modes") in orders
    assert not any("n_tr" in o for o in orders)
    breathing = default_orders(ModelParams(n_tr=2, omega_resp=2 * np.pi * 0.25))
    assert [o["n_tr"] for o in breathing if "n_tr" in o] == [1, 2, 3]
