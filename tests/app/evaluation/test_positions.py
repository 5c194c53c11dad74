"""3-D errors (app/evaluation/positions.py) against distances known by construction: predictions
offset from the reference by (3, 4, 0) mm at held-out markers and (0, 0, 1) mm at measurement
markers, and farther in frames that are not locked."""

from types import SimpleNamespace

import numpy as np
import pytest

from app.evaluation.positions import distance_stats, position_scores, reference_positions


def _case(F=50, M=4):
    rng = np.random.default_rng(0)
    ref = rng.normal(0, 10, (F, M, 3))
    is_meas = np.array([True, True, False, False])
    locked = np.arange(F) >= 10
    prior = ref.copy()
    prior[:, ~is_meas] += (3.0, 4.0, 0.0)
    prior[:, is_meas] += (0.0, 0.0, 1.0)
    prior[~locked] += (0.0, 0.0, 12.0)                    # before the lock: far off
    prior[20, 2] = np.nan                                  # a prediction missing
    results = SimpleNamespace(position_prior_mm=prior, position_ahead_mm=prior[None] + (0.0, 0.0, 0.0),
                              horizons_s=np.array([0.1]), is_measurement=is_meas, locked=locked, n_frames=F,
                              n_markers=M)
    return results, ref, locked


def test_distances_over_locked_frames_are_the_offsets():
    results, ref, locked = _case()
    rows = np.arange(50) >= 5
    s = position_scores(results, ref, rows)
    assert set(s) == {"prior", "ahead 0.1000 s"}
    held, meas = s["prior"]["held_out_locked"], s["prior"]["measurement_locked"]
    assert held.mean == pytest.approx(5.0) and held.max == pytest.approx(5.0) and held.n == 2 * 40 - 1
    assert meas.mean == pytest.approx(1.0) and meas.rms == pytest.approx(1.0)
    every = s["prior"]["measurement"]                      # frames 5..9 are 13 mm off (z: 1 + 12)
    assert every.max == pytest.approx(13.0) and every.mean == pytest.approx((5 * 13 + 40 * 1) / 45)


def test_nothing_to_score_and_mismatched_tracks():
    results, ref, _ = _case()
    empty = distance_stats(results.position_prior_mm, ref, np.zeros(4, bool), np.ones(50, bool))
    assert empty.mean is None and empty.n == 0
    assert position_scores(SimpleNamespace(position_prior_mm=None), ref, np.ones(50, bool)) == {}
    assert reference_positions(results) == (None, None)
    with pytest.raises(ValueError, match="do not match"):
        reference_positions(results, tracks_position_mm=np.zeros((50, 3, 3)))
    got, name = reference_positions(results, tracks_position_mm=ref)
    assert name == "measured" and np.array_equal(got, ref)
