"""``membrane app``: a session, a viser server with the app's message guards, and the app on it
(with the Export button wired to :func:`app.export.export_playback`)."""

from __future__ import annotations

from pathlib import Path

import viser

from estimator import ModelParams

from ..export import export_playback
from ..sample import ensure_sample_recording
from ..session import Selection, Session
from .app import MembraneApp
from .patches import guard_gui_messages, quiet_malformed_frames

__all__ = ["serve"]


def serve(recording=None, *, host: str = "127.0.0.1", port: int = 8080, model: ModelParams | None = None,
          selection: Selection = Selection(), log=print, block: bool = True, export_root=None, save_dir=None,
          b_points=None, b_source: str = "the parameters file"):
    """Start the app on ``recording`` (a recording directory or a tracks file; default: the sample
    recording); returns ``(server, app)`` when ``block`` is False. ``save_dir``: where the panel's
    "Save model" writes ``fitted.json`` (none: saving is off). ``b_points``: a point model
    (:class:`estimator.points.model.PointModel`, from ``b_source``) shown as B beside the membrane model."""
    path = Path(recording) if recording is not None else ensure_sample_recording()
    # The app's matrix products are small (per-frame mesh and marker updates): BLAS threads
    # only slow them on these 2-core machines, so the whole app process uses one.
    from threadpoolctl import threadpool_limits

    threadpool_limits(1, user_api="blas")
    session = Session(path, model, selection, log=log)
    b = None
    if b_points is not None:           # refused (a ValueError) before a port is taken
        from ..session.points import point_comparison

        b = point_comparison(session, b_points, b_source)
    server = viser.ViserServer(host=host, port=port, verbose=False)
    if port and server.get_port() != port:       # viser moves to the next free port: say so
        log(f"membrane app: port {port} was taken; serving at port {server.get_port()} instead")
    guard_gui_messages(server)
    quiet_malformed_frames()
    app = MembraneApp(server, session, save_dir=save_dir, exporter=export_playback, b=b)
    if export_root is not None:
        app.export_root = Path(export_root)
    log(f"membrane app: {path} ({session.n_frames} frames, {session.n_markers} markers) at http://{host}:{server.get_port()}")
    if not block:
        return server, app
    try:
        server.sleep_forever()
    except KeyboardInterrupt:
        server.stop()
    return server, app
