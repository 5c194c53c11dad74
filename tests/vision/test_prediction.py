"""A tracker's prediction per point (vision/prediction.py): the estimator's, or its own last
measurement with a growing standard deviation, against the closed form."""

import numpy as np

from vision.prediction import prediction_or_coast


def test_the_estimators_prediction_where_finite():
    u, s = prediction_or_coast(1.0, np.array([0.5, np.nan, 2.0]), np.array([0.1, 0.2, np.inf]), np.zeros(3),
                               np.zeros(3), 0.3, 20.0)
    assert np.array_equal(u, [0.5, 0.0, 0.0]) and np.array_equal(s, [0.1, np.inf, np.inf])   # either not finite: unknown


def test_without_an_estimator_the_last_measurement_coasts():
    last_u, last_t = np.array([1.5, np.nan]), np.array([0.25, -np.inf])
    u, s = prediction_or_coast(0.5, None, None, last_u, last_t, 0.3, 20.0)
    assert np.array_equal(u, [1.5, 0.0])
    assert s[0] == 0.3 + 20.0 * 0.25 and s[1] == np.inf
