"""A point model (:mod:`estimator.points.model`, ``membrane fit --model points``) beside the session's
membrane model: ``membrane app TRACKS --params points.json`` opens the tracks with the
membrane model to tune (A) and the fitted point model as B, the baseline it is compared with.

The point model predicts each marker's 3-D position. B shows those positions in the scene,
their deflections along the session's normal in the plots (the same frame as A's, so the two
are drawn and scored alike), and ``membrane evaluate``'s numbers on its results in the panel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimator.points.model import PointModel
from formats import Tracks

from ..points import run_point_tracks
from .views import PanelMetrics


@dataclass(frozen=True)
class PointPrediction:
    """What the app draws of a point-model run (F frames, n markers): ``prior_mm`` and
    ``prior_std_mm``, the deflection along the session's normal and its standard deviation;
    ``position_prior_mm`` (F, n, 3), the predicted 3-D positions (world, mm)."""

    prior_mm: np.ndarray
    prior_std_mm: np.ndarray
    position_prior_mm: np.ndarray


@dataclass(frozen=True, eq=False)
class PointComparison:
    """A point model run over a session's tracks, shown as B (:attr:`app.viewer.MembraneApp.b_model`).

    ``is_measurement``: the point model's own measurement markers (those it was fitted with; its
    held-out metrics are over the others, which may differ from A's)."""

    model: PointModel
    run: PointPrediction
    metrics: PanelMetrics
    is_measurement: np.ndarray
    source: str = "the parameters file"

    def describe(self) -> str:
        m = self.model
        held = np.flatnonzero(~self.is_measurement).tolist()
        return (f"B: the point model of {self.source} (3-D positions; cardiac "
                f"{m.f_cardiac_hz:.4g} Hz{f', respiratory {m.f_resp_hz:.4g} Hz' if m.f_resp_hz else ''}; its "
                f"held-out markers {held}); change the model to compare it (A) with B")


def point_comparison(session, model: PointModel, source: str = "the parameters file") -> PointComparison:
    """Run ``model`` over ``session``'s 3-D positions (``membrane run --params``'s filter and
    results, :func:`app.points.run_point_tracks`) in the session's membrane frame, and score it
    as the panel scores A. A ValueError names a model that does not fit the input."""
    if not isinstance(model, PointModel):
        raise ValueError(f"expected a PointModel, got {type(model).__name__}")
    if model.n_markers != session.n_markers:
        raise ValueError(f"the point model was fitted to {model.n_markers} markers; {session.source} has "
                         f"{session.n_markers}")
    tracks = Tracks(t=session.t, position_mm=session.positions, frame=session.frame)
    results, run = run_point_tracks(tracks, model, horizons_s=(0.1,), log=lambda *a: None)
    pred = PointPrediction(prior_mm=results.prior_mm, prior_std_mm=results.prior_std_mm,
                           position_prior_mm=run.prior_mm)
    return PointComparison(model=model, run=pred, metrics=session.results_metrics(results, results.is_measurement),
                           is_measurement=results.is_measurement, source=str(source))


__all__ = ["PointComparison", "PointPrediction", "point_comparison"]
