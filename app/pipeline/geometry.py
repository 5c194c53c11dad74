"""Where a run's markers are: the membrane frame, each marker's membrane coordinates and its
measured deflections (:func:`marker_geometry`), and the estimator config of a model for them
(:func:`make_config`)::

    geo = marker_geometry(tracks)
    config = geo.config(measurement=range(30), model=ModelParams())
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimator import MembraneConfig, ModelParams
from formats import DEFAULT_RADIUS_MARGIN, MembraneFrame, Tracks, fit_frame_to_points

__all__ = ["MarkerGeometry", "make_config", "marker_geometry"]


@dataclass(frozen=True, eq=False)
class MarkerGeometry:
    """Where the markers of a run are.

    Attributes
    ----------
    frame : MembraneFrame
    xy_mm : ndarray of shape (n_markers, 2)
        Membrane coordinates of each marker.
    measured_mm : ndarray of shape (F, n_markers)
        Measured deflection, NaN where the marker is missing.
    rimless : bool
        True when the frame was fitted to the markers (tracks without a membrane frame): its
        radius is then a modelling choice (``ModelParams.radius_margin``).
    """

    frame: MembraneFrame
    xy_mm: np.ndarray
    measured_mm: np.ndarray
    rimless: bool = False

    def frame_for(self, model: ModelParams) -> MembraneFrame:
        """The frame a model runs in: this one, or, without a rim, with the model's radius margin."""
        if not self.rimless or model.radius_margin is None:
            return self.frame
        r = float(np.hypot(self.xy_mm[:, 0], self.xy_mm[:, 1]).max())
        f = self.frame
        return MembraneFrame(f.center_mm, f.normal, f.x_axis, model.radius_margin * max(r, 1e-6))

    def config(self, measurement, model: ModelParams) -> MembraneConfig:
        """The estimator config of ``model`` for these markers (see :func:`make_config`)."""
        return make_config(self.xy_mm, self.frame_for(model), measurement, model)


def marker_geometry(tracks: Tracks, *, radius_margin: float = DEFAULT_RADIUS_MARGIN) -> MarkerGeometry:
    """Membrane frame, marker membrane coordinates and measured deflections of tracks.

    Each marker's ``(x, y)`` is its mean position over the frames where it was seen,
    projected into the rim plane. Without a frame in the file, the plane is fitted through
    the markers' mean positions (:func:`formats.fit_frame_to_points`).
    """
    seen = tracks.available()
    never = np.flatnonzero(~seen.any(axis=0))
    if never.size:
        raise ValueError(f"markers {never.tolist()} have no finite position in any frame of the tracks")
    with np.errstate(invalid="ignore"):
        mean_pos = np.nanmean(np.where(seen[..., None], tracks.position_mm, np.nan), axis=0)
    frame = tracks.frame if tracks.frame is not None else fit_frame_to_points(mean_pos, radius_margin=radius_margin)
    xy, _ = frame.to_membrane(mean_pos)
    _, u = frame.to_membrane(tracks.position_mm)
    return MarkerGeometry(frame, xy, np.where(seen, u, np.nan), rimless=tracks.frame is None)


def make_config(xy: np.ndarray, frame: MembraneFrame, measurement, model: ModelParams) -> MembraneConfig:
    """An estimator config of ``model`` for markers at membrane coordinates ``xy`` (n_markers, 2)."""
    r = np.hypot(xy[:, 0], xy[:, 1])
    outside = np.flatnonzero(r >= frame.radius_mm)
    if outside.size:
        raise ValueError(
            f"markers {outside.tolist()} lie at r = {r[outside].round(2).tolist()} mm, outside the membrane "
            f"radius {frame.radius_mm:.2f} mm"
        )
    return MembraneConfig.from_model(model, marker_r_mm=r, marker_phi=np.arctan2(xy[:, 1], xy[:, 0]),
                                     measurement=tuple(measurement), radius_mm=frame.radius_mm)
