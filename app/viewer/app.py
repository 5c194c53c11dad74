"""``membrane app``: the viser web app over a :class:`app.session.Session`.

The modules that import viser are this package's and :mod:`app.export`. The GUI reads the
session's results and never computes them: model changes go to :meth:`Session.set_model`
(background re-run, latest wins), and every frame is drawn from :meth:`Session.frame_view`
into handles created once and updated in place (``server.atomic()`` batches a frame's
updates), except the membrane, a vertex-coloured GLB re-sent each frame (viser's simple
meshes have one colour; :func:`app.viewer.drawing.glb_mesh`). All browser tabs share one state.

Scene (world = left camera frame, shown in metres): the reconstructed membrane in smooth
colours of its deflection or standard deviation (the colour bar in the panel gives the scale
in mm; ``error`` colours the held-out markers by their prediction's error), measured markers (green),
predicted markers (blue, the prediction made before the frame's update), held-out markers
(orange, their measured or true position with an error segment to the prediction),
markers not measured (grey) or rejected (red), the points of interest of a markerless recording
(cyan diamonds at their predictions; they are held-out markers too), the rim circle and membrane frame, and the
two cameras as frusta showing their current images, and the occlusion timeline (markers x
frames) below the membrane, which a click on jumps to that frame and marker.

The app is one class, :class:`MembraneApp`, assembled from its parts, each a module:
:mod:`.scene` (the 3-D scene), :mod:`.timeline` (occlusion timeline and playback),
:mod:`.plots` (plots and metrics), :mod:`.panel` (the GUI panel); :mod:`.patches` holds what
the app adds to viser's message handling, :mod:`.drawing` colours and geometry helpers.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import viser

from ..session import Session
from .panel import PanelMixin
from .plots import PlotsMixin
from .scene import SceneMixin
from .timeline import TimelineMixin

__all__ = ["MembraneApp"]


class MembraneApp(PanelMixin, SceneMixin, TimelineMixin, PlotsMixin):
    """The scene and GUI for one session; :meth:`show` draws a frame, :meth:`close` detaches it.

    ``exporter``: what the panel's Export button calls (:func:`app.export.export_playback`;
    None: no Export button works, e.g. in an export itself). ``b``: a point model's
    :class:`app.session.points.PointComparison`, shown as B from the start."""

    def __init__(self, server: viser.ViserServer, session: Session, *, scene_images: bool = True,
                 headless: bool = False, save_dir=None, exporter=None, b=None):
        self.server, self.s = server, session
        self.exporter = exporter
        self.save_dir = None if save_dir is None else Path(save_dir)   # where "Save model" writes fitted.json
        self.scene_images = scene_images   # the cameras' images on their frusta
        self.headless = headless           # no browser sees the panel (an export): its images are not drawn
        self.frame = 0
        held = np.flatnonzero(~session.current.is_measurement)
        self.selected_marker = int(held[0]) if held.size else 0
        self.selected_point = None
        self._lock = threading.RLock()
        self._seq_lock = threading.Lock()
        self._seq = 0                 # requests to draw a frame, newest last (see show)
        self._plot_t = 0.0            # when the plot's "now" marker was last moved
        self.playing = False  # while True, the next frames are decoded ahead
        self.last_export = None   # what the Export button wrote last (app.export.export_playback)
        self.b_model = None       # A/B: a pinned SessionModel shown beside the current one
        self.export_root = Path("membrane-exports")          # where the Export button writes (serve sets it)
        self._color_by = "deflection"
        self._coordinate = "deflection"        # what the deflection plot shows of the marker (COORDINATES)
        self._suppress = False
        self._estimate = "filtered"
        self._syncing = False     # True while the model's widgets are set from the session (not a user change)
        # decoded frames, read ahead in a thread during playback (decoding is ~2.4 ms a pair)

        self._decoder = ThreadPoolExecutor(max_workers=1, thread_name_prefix="membrane-decode")
        self._decoded: dict = {}
        server.gui.configure_theme(show_share_button=False, control_width="large")
        server.gui.main_panel.dock_right()
        self._scale_mm = max(2.0, float(np.nanmax(np.abs(session.measured))) if np.isfinite(session.measured).any() else 10.0)
        self._build_scene()
        self._build_gui()
        session.listeners.append(self._on_results)
        if b is not None:                  # a point model to compare with (app.session.points)
            self._pin_b(True, b)
        self.show(0)

    def close(self) -> None:
        """Stop listening to the session (the session outlives this app, e.g. after an export)."""
        if self._on_results in self.s.listeners:
            self.s.listeners.remove(self._on_results)
        self._decoder.shutdown(wait=False)
