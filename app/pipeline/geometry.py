"""Where a run's markers are: the membrane frame, each marker's membrane coordinates and its
measured deflections (:func:`marker_geometry`), and the estimator config of a model for them
(:func:`make_config`)::

    geo = marker_geometry(tracks)
    config = geo.config(measurement=range(30), model=ModelParams())
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from estimator import MembraneConfig, ModelParams
from formats import DEFAULT_RADIUS_MARGIN, MembraneFrame, Tracks, fit_frame_to_points

if TYPE_CHECKING:              # (annotations only: the run's module loads the filter)
    from estimator import FilterRun

__all__ = ["MarkerGeometry", "make_config", "marker_geometry", "seen_markers"]


def seen_markers(tracks: Tracks, *, source="the tracks", log=print) -> Tracks:
    """The tracks without the markers that have no finite position in any frame (a marker the
    vision never measured: the spec allows it, and a run cannot place it), said in a note; a
    ValueError where fewer than two markers are left. The kept markers' indices in the file are
    the ``marker_index`` of the tracks (and of the results written from them)."""
    seen = tracks.available().any(axis=0)
    if seen.all():
        return tracks
    never = np.flatnonzero(~seen)
    kept = np.flatnonzero(seen)
    if kept.size < 2:
        raise ValueError(f"{source}: {kept.size} of {tracks.n_markers} markers have a finite position in any frame; a "
                         "run needs at least two")
    log(f"note: {source}: markers {never.tolist()} have no finite position in any frame: left out ({kept.size} markers "
        "run; the results' marker_index gives each one's index in the file)")
    M = tracks.n_markers
    extra = {}
    for k, v in tracks.extra.items():
        v = np.asarray(v)
        if v.ndim >= 1 and v.shape[0] == M and v.shape[0] != tracks.n_frames:
            extra[k] = v[kept]                                   # (M, ...)
        elif v.ndim >= 2 and v.shape[:2] == (tracks.n_frames, M):
            extra[k] = v[:, kept]                                # (F, M, ...)
        else:
            extra[k] = v
    prev = np.asarray(tracks.extra.get("marker_index", np.arange(M)))
    extra["marker_index"] = prev[kept]
    return Tracks(tracks.t, tracks.position_mm[:, kept], tracks.frame, extra)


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


def reported_frame(run: FilterRun, frame: MembraneFrame, xy: np.ndarray, *, seen_from=None):
    """The membrane frame a results file reports, the markers' coordinates in it, and the shift (n_markers,)
    of every deflection from ``frame`` to it.

    The rim plane that vision finds from the aperture's edge is known only to about 0.2 mm along
    its normal on renders that are not the simulator's (the disparity of an edge profile is biased
    by a few hundredths of a pixel, 2.2 mm of depth per pixel at this rig's baseline), while the
    markers triangulate to about 0.02 mm. With the residual frame states the filter estimates the
    plane the markers' motion rests on (the modes are zero at the rim): ``offset + tilt_x x / a +
    tilt_y y / a`` is what every deflection measured from ``frame`` carries. Those states do not
    move, so their estimate after the last frame is also the smoothed one; the results report the
    plane moved by it, and deflections from that plane. Without frame states (or with a
    non-finite estimate) ``frame`` as it is.

    ``seen_from`` (3,): where the rim was triangulated from (the middle of the stereo baseline). A
    depth bias of the rim moves its centre along the line of sight, so the new centre is where that
    line meets the new plane (on a foreign render, 0.28 mm off the true axis when moved along the
    normal instead, 0.12 mm this way); without it, the centre moves along the normal."""
    n = xy.shape[0]
    if not run.config.frame_states or run.states.shape[0] == 0:
        return frame, xy, np.zeros(n)
    o, tx, ty = run.states[-1, -3:]
    if not np.all(np.isfinite([o, tx, ty])):
        return frame, xy, np.zeros(n)
    a = frame.radius_mm
    new = frame.moved(o, tx, ty)
    if seen_from is not None:
        d = frame.center_mm - np.asarray(seen_from, float)
        d /= np.linalg.norm(d)
        if abs(d @ new.normal) > 0.5:
            c = frame.center_mm + ((new.center_mm - frame.center_mm) @ new.normal) / (d @ new.normal) * d
            new = MembraneFrame.from_plane(c, new.normal, a)
    new_xy, _ = new.to_membrane(frame.to_world(xy))
    return new, new_xy, o + tx * xy[:, 0] / a + ty * xy[:, 1] / a
