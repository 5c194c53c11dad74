"""What a recording's run tracks: markers or the surface's own texture, and the points of interest.

:func:`recording_vision` finds the rim and decides the surface (``--surface``: ``recording.json``'s
``membrane.surface``; where it says nothing, markers, and the texture where no marker is found), and
builds the tracker (:class:`vision.tracking.StereoTracker` or :class:`vision.texture.TextureTracker`).
The points of interest (``--points-xy``, else ``points_xy_mm``) come first in the results, predicted
and never measurements; :func:`placed_points` puts them, at the end of a run, in the plane the run
found rather than the rim's (:func:`app.pipeline.run.reported_frame`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from estimator import FilterRun, ModelParams, run_filter
from formats import MembraneFrame
from vision.rim import find_rim
from vision.texture import TextureParams, TextureTracker
from vision.texture_map import initialise_texture
from vision.tracking import FrameTracks, StereoTracker, initialise

from .geometry import make_config, reported_frame

__all__ = ["RecordingVision", "Points", "points_of_interest", "recording_vision", "placed_points", "padded"]


@dataclass(frozen=True, eq=False)
class RecordingVision:
    """What a recording's run tracks: the points in the results' order and the tracker.

    Attributes
    ----------
    surface : {'markers', 'texture'}
    frame : formats.MembraneFrame
        The rim's frame.
    xy_mm : ndarray of shape (P + T, 2)
        The points of interest (first, in the given order), then the tracked markers or texture points.
    n_poi : int
        P: points of interest (predicted, never measurements).
    tracker : vision.tracking.StereoTracker or vision.texture.TextureTracker
        Measures the T tracked points (the marker tracker) or all P + T (the texture tracker).
    markers : vision.MarkerMap or vision.texture.TextureMap
    """

    surface: str
    frame: MembraneFrame
    xy_mm: np.ndarray
    n_poi: int
    tracker: object
    markers: object

    @property
    def tracks_all(self) -> bool:
        """Whether the tracker measures the points of interest too (the texture tracker does)."""
        return isinstance(self.tracker, TextureTracker)


def points_of_interest(rec, points_xy=None) -> np.ndarray:
    """The run's points of interest (P, 2): ``points_xy`` (``--points-xy``) where given, else the
    recording's ``points_xy_mm``, else none."""
    if points_xy is not None:
        return np.asarray(points_xy, float).reshape(-1, 2)
    meta = getattr(rec, "meta", None)
    pts = None if meta is None else meta.points_xy_mm
    return np.zeros((0, 2)) if pts is None else np.asarray(pts, float).reshape(-1, 2)


def recording_vision(rec, cal, *, surface: str = "auto", points_xy=None, tracker_options: dict | None = None,
                     log=print) -> RecordingVision:
    """The rim, what is tracked and its tracker, for ``surface`` ('auto': the recording's
    ``membrane.surface``; where it says nothing, markers, and the texture where no marker is found)."""
    pois = points_of_interest(rec, points_xy)
    said = (rec.meta.raw.get("membrane") or {}).get("surface") if hasattr(rec, "meta") else None
    kind = surface if surface != "auto" else (said or "markers")
    if kind == "markers":
        try:
            frame, markers, tparams = initialise(rec, cal)
        except ValueError as e:
            if surface != "auto" or said is not None or "no markers were found" not in str(e):
                raise
            log("no markers found: following the membrane's own texture (--surface texture; --surface markers "
                "to insist on markers)")
            kind = "texture"
        else:
            if tracker_options:
                tparams = replace(tparams, **tracker_options)
            tracker = StereoTracker(cal, frame, markers, tparams, marker_diameter_mm=rec.marker_diameter_mm)
            return RecordingVision("markers", frame, np.vstack([pois, markers.xy_mm]), pois.shape[0], tracker,
                                   markers)
    ks = np.unique(np.linspace(0, rec.n_frames - 1, min(30, rec.n_frames)).astype(int))
    grays = [rec.gray(int(k)) for k in ks]
    frame, _ = find_rim(cal, [g[0] for g in grays], [g[1] for g in grays])
    _check_on_membrane(pois, frame)
    tparams = replace(TextureParams(), **(tracker_options or {}))
    texture, tparams, poi_ref = initialise_texture(rec, cal, frame, params=tparams, points_xy=pois, log=log)
    log(f"texture: {len(texture)} of {texture.candidates} surface points followed by their texture")
    tracker = TextureTracker(cal, frame, texture, tparams, extra_xy=pois, extra_reference=poi_ref)
    return RecordingVision("texture", frame, tracker.xy_mm, pois.shape[0], tracker, texture)


def _check_on_membrane(pois: np.ndarray, frame: MembraneFrame) -> None:
    r = np.hypot(pois[:, 0], pois[:, 1]) if pois.size else np.zeros(0)
    if (r > frame.radius_mm).any():
        i = int(np.argmax(r))
        raise ValueError(f"point of interest {i} ({pois[i, 0]:g}, {pois[i, 1]:g}) mm lies {r[i]:.4g} mm from the "
                         f"rim's centre, beyond the membrane found ({frame.radius_mm:.2f} mm radius)")


def placed_points(run: FilterRun, model: ModelParams, frame: MembraneFrame, xy: np.ndarray, P: int,
                  measured: np.ndarray, horizons_s, eye, log):
    """The points of interest placed in the plane the run found (:func:`reported_frame`), not in the
    rim's: the given ``(x, y)`` are the spec's membrane coordinates, whose plane the rim's edge gives
    only to a few tenths of a mm. The run is repeated on the same measurements with the points moved
    there; they are never measurements, so every state is the same and only their read-out moves.
    This uses the frame states' estimate after the last frame (as the results' frame does)."""
    new, _, _ = reported_frame(run, frame, xy, seen_from=eye)
    if new is frame:
        return xy, run
    moved_xy = xy.copy()
    moved_xy[:P] = frame.to_membrane(new.to_world(xy[:P]))[0]
    shift = float(np.max(np.hypot(*(moved_xy[:P] - xy[:P]).T)))
    if shift < 1e-3:
        return xy, run
    cfg = make_config(moved_xy, frame, run.config.measurement, model)
    again = run_filter(cfg, run.t, measured, horizons_s=horizons_s)
    if not np.allclose(again.states, run.states, rtol=1e-6, atol=1e-6, equal_nan=True):
        log("warning: placing the points of interest changed the filter's states; kept them in the rim's plane")
        return xy, run
    log(f"points of interest placed in the plane the run found (moved up to {shift:.3f} mm from the rim's)")
    return moved_xy, again


@dataclass(frozen=True)
class Points:
    """Points by their membrane coordinates (what the tracks' ``marker_rest_xy_mm`` records)."""

    xy_mm: np.ndarray


def padded(ft, P: int):
    """A marker tracker's frame tracks with P unmeasured rows (the points of interest) first."""
    if P == 0:
        return ft

    def pad(a, fill):
        extra = np.full((P,) + a.shape[1:], fill, dtype=a.dtype)
        return np.concatenate([extra, a])

    return FrameTracks(pad(ft.position_mm, np.nan), pad(ft.uv_left, np.nan), pad(ft.uv_right, np.nan),
                       pad(ft.predicted_left, np.nan), pad(ft.predicted_right, np.nan), pad(ft.window_half, 0),
                       pad(ft.source, 0), pad(ft.rejected, False))
