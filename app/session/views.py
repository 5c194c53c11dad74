"""What a session shows: its choices (colourings, estimates, coordinates, occlusion codes) and the
views it hands the app (:class:`FrameView`, :class:`PointSeries`, :class:`MarkerSeries`), the
model it runs (:class:`SessionModel`) and the panel's metrics (:class:`PanelMetrics`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimator import FilterRun, MembraneConfig, ModalBasis, ModelParams

from ..evaluation.metrics import ErrorStats

#: What the app colours by: the membrane's deflection or its standard deviation, or (``error``)
#: the held-out markers by their prediction's error against the truth (or, without truth, the
#: measurement); the membrane then shows its deflection. The truth is known at the markers only.
COLOR_BY = ("deflection", "std", "error")


#: What the membrane shows: the filter's estimate from the frames so far, or the RTS-smoothed one from all frames.
ESTIMATES = ("filtered", "smoothed")


@dataclass(frozen=True)
class Selection:
    """Which markers are measurement (collocation) points: ``n_measurement`` chosen at random
    with ``seed`` (None: the default, :func:`estimator.select_measurement`)."""

    n_measurement: int | None = None
    seed: int = 0


@dataclass(frozen=True)
class PanelMetrics:
    """The app panel's numbers: those of ``membrane evaluate`` (:func:`app.evaluation.evaluate`,
    the same call) on this run's results, after the start-up (``skip_s``), against ``reference``.

    ``held_out`` and ``measurement`` are the one-frame-ahead deflection errors (the paper's), and
    ``held_out_100ms`` the held-out error 0.1 s ahead; ``available_per_frame`` the
    measurements that entered the filter per frame; ``within_1sigma`` the fraction of held-out
    errors within one predicted standard deviation. ``held_out_3d`` (with truth) is what an
    evaluator comparing 3-D positions gets: the distance of each held-out marker's predicted
    position (its predicted deflection placed in the vision's membrane frame) from its true
    position, which also holds the frame's error and the marker's in-plane error.
    """

    reference: str
    skip_s: float
    held_out: ErrorStats
    measurement: ErrorStats
    held_out_100ms: ErrorStats
    available_per_frame: float
    within_1sigma: float | None = None
    held_out_3d: ErrorStats | None = None


@dataclass(frozen=True, eq=False)
class SessionModel:
    """A model installed in the session and everything computed from it.

    Attributes
    ----------
    model : ModelParams
    selection : Selection
        With ``n_measurement`` resolved to a number.
    config : MembraneConfig
    run : FilterRun
        The run over the cached measurements (with ``alpha_cov``).
    basis : ModalBasis
    mesh_psi : ndarray of shape (V, N_R)
        The read-out rows of the mesh vertices (:func:`estimator.point_rows`: the
        eigenfunctions, then the residual frame's ``[1, x / a, y / a]`` when the model has it).
    readout : ndarray of int
        The state indices those rows read (:func:`estimator.filter.estimator.readout_index`).
    is_measurement : ndarray of bool, shape (n_markers,)
    metrics : PanelMetrics
    """

    model: ModelParams
    selection: Selection
    config: MembraneConfig
    run: FilterRun
    basis: ModalBasis
    mesh_psi: np.ndarray
    readout: np.ndarray
    is_measurement: np.ndarray
    metrics: PanelMetrics


@dataclass(frozen=True, eq=False)
class FrameView:
    """What the GUI shows for one frame (world frame, mm; n_markers markers, V mesh vertices).

    Attributes
    ----------
    k : int
    t : float
    mesh_vertices : ndarray of shape (V, 3)
        The reconstructed membrane.
    mesh_faces : ndarray of int, shape (T, 3)
    estimate : {'filtered', 'smoothed'}
        What the mesh shows: the filter's posterior (from frames up to k) or the RTS-smoothed
        estimate (from all frames).
    mesh_mean, mesh_std : ndarray of shape (V,)
        That deflection and its standard deviation at the vertices.
    color_by : str
        What ``mesh_values`` is (one of :data:`COLOR_BY`).
    mesh_values : ndarray of shape (V,)
        The values to colour the mesh by (the deflection, also for ``error``).
    measured : ndarray of shape (n_markers, 3)
        Measured marker positions, NaN where not measured.
    predicted, posterior : ndarray of shape (n_markers, 3)
        The prior (prediction before this frame's update) and the posterior.
    truth : ndarray of shape (n_markers, 3) or None
        True positions when known.
    is_measurement : ndarray of bool, shape (n_markers,)
    rejected : ndarray of bool, shape (n_markers,)
        Rejected by the tracking gates or the filter's gate.
    """

    k: int
    t: float
    estimate: str
    mesh_vertices: np.ndarray
    mesh_faces: np.ndarray
    mesh_mean: np.ndarray
    mesh_std: np.ndarray
    color_by: str
    mesh_values: np.ndarray
    measured: np.ndarray
    predicted: np.ndarray
    posterior: np.ndarray
    truth: np.ndarray | None
    is_measurement: np.ndarray
    rejected: np.ndarray


@dataclass(frozen=True, eq=False)
class PointSeries:
    """Posterior deflection over time at a membrane point: ``t``, ``mean``, ``std``, each (F,)."""

    t: np.ndarray
    mean: np.ndarray
    std: np.ndarray


@dataclass(frozen=True, eq=False)
class MarkerSeries:
    """One marker over time, each (F,): measured (NaN where missing), prior, posterior, truth (or
    None), smoothed (or None until the smoothed estimate has been computed), the prior's std."""

    t: np.ndarray
    measured: np.ndarray
    prior: np.ndarray
    posterior: np.ndarray
    truth: np.ndarray | None
    smoothed: np.ndarray | None = None
    prior_std: np.ndarray | None = None


#: What the deflection plot can show of a marker (:meth:`Session.marker_coordinate_series`).
COORDINATES = ("deflection", "x", "y", "z")


#: The occlusion timeline's codes (:meth:`Session.occlusion_states`).
OCCLUSION_CODES = ("measured", "not measured", "rejected", "held out", "hidden but measured")


def finite_or_none(v) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


def held_out_mean(model) -> float | None:
    """Mean error one frame ahead at the held-out markers of a session model (None without any)."""
    try:
        v = model.metrics.held_out.mean
    except AttributeError:
        return None
    return None if v is None else float(v)


def mm_text(v) -> str:
    return "n/a" if v is None else f"{v:.3f} mm"

