"""Exact samples of the filter's own model (estimator/simulate.py): their noise and missing fraction."""

import numpy as np

from tests.estimator.fit.test_identify import _problem


def test_sample_model_noise_and_missing_fraction():
    truth, _, build, t, measured, clean = _problem(0)
    seen = ~np.isnan(measured)
    assert abs(seen.mean() - 0.5) < 0.02
    resid = (measured - clean)[seen]
    assert abs(resid.std() / truth.sigma_v_mm - 1) < 0.03
    assert abs(resid.mean()) < 4 * truth.sigma_v_mm / np.sqrt(resid.size)
