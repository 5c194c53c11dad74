"""``membrane export``: a recording's playback as a viser scene file and a static viewer.

The scene is drawn frame by frame by a second :class:`app.viewer.MembraneApp` over the same
:class:`app.session.Session`, on its own viser server that no browser connects to, and recorded
with viser's serializer (``ViserServer.get_scene_serializer``; a sleep of one frame period, times
``every``, between frames). Two files come out:

``membrane.viser``
    viser's scene recording. Any viser client plays it over HTTP:
    ``viewer.html?playbackPath=membrane.viser`` (``python -m http.server`` in the folder).
``index.html``
    The same recording inside viser's built client (what viser's own ``as_html`` writes): one
    self-contained page that opens offline, from disk.
``viewer.html``
    viser's client alone (for ``playbackPath``).

What the export keeps: everything in the 3-D scene, frame by frame (the membrane in its colour
bands, the markers, the error segments, the rim, the timeline and its cursor, the cameras and,
with ``images``, their current images). What it drops: every GUI panel (viser does not record
GUI elements: no controls, plots, metrics or camera images in the panel) and all interaction
with the model: it is a playback of one run, with viser's own play/pause and time slider.
"""

from __future__ import annotations

import base64
from pathlib import Path

import numpy as np

__all__ = ["export_playback"]


def _client_html() -> str:
    import viser

    path = Path(viser.__file__).parent / "client" / "build" / "index.html"
    if not path.is_file():
        raise ValueError(f"viser's built client is missing ({path}): reinstall viser")
    return path.read_text()


def export_playback(session, out_dir, *, every: int = 1, seconds: float | None = None, images: bool = False,
                    color_by: str = "deflection", exaggerate: float = 1.0, progress=None) -> dict:
    """Record the playback of ``session``'s current run into ``out_dir`` (created).

    Parameters
    ----------
    every : int
        Record every ``every``-th frame (the playback keeps real time).
    seconds : float, optional
        Only the first ``seconds`` of the recording.
    images : bool
        Also the cameras' images on their frusta (large: about 20 kB a frame each).
    color_by, exaggerate
        The membrane's colouring and the deflection's exaggeration, as the app's View controls.

    Returns the paths written and the frame count.
    """
    import viser

    from formats import write_bytes_atomic, write_text_atomic

    from .session import COLOR_BY
    from .viewer.app import MembraneApp

    if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 1:
        raise ValueError(f"--every must be a whole number >= 1, got {every!r}")
    if seconds is not None and not (np.isfinite(seconds) and seconds > 0):
        raise ValueError(f"--seconds must be > 0, got {seconds!r}")
    if color_by not in COLOR_BY:
        raise ValueError(f"colour by must be one of {COLOR_BY}, got {color_by!r}")
    if not (np.isfinite(exaggerate) and 1.0 <= exaggerate <= 50.0):
        raise ValueError(f"exaggerate must be in [1, 50], got {exaggerate!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = session.t
    last = t.size if seconds is None else int(np.searchsorted(t, t[0] + seconds, side="right"))
    frames = list(range(0, max(last, 1), every))
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    app = None
    try:
        app = MembraneApp(server, session, scene_images=images, headless=True)
        app.g_color.value = color_by                 # the controls' callbacks set the colouring and redraw
        app.g_exaggerate.value = float(exaggerate)
        app.render_frame(frames[0])
        serializer = server.get_scene_serializer()
        for i, k in enumerate(frames):
            if i:
                serializer.insert_sleep(float(t[k] - t[frames[i - 1]]))
            app.render_frame(k)
            if progress is not None:
                progress(i + 1, len(frames))
        if len(frames) > 1:
            serializer.insert_sleep(float(np.median(np.diff(t))) * every)   # the last frame is shown too
        data = serializer.serialize()
    finally:
        if app is not None:
            app.close()                                  # this app leaves with its server
        server.stop()
    client = _client_html()

    # what viser's StateSerializer.as_html writes (the recording as the client's embedded data),
    # from the bytes already serialised (a serializer serialises once)
    inject = (f'<script>window.__VISER_EMBED_DATA__="{base64.b64encode(data).decode("ascii")}";'
              "window.__VISER_EMBED_CONFIG__={darkMode:false};</script>")
    head_end = client.index("</head>")
    paths = {
        "viser": write_bytes_atomic(out / "membrane.viser", data),
        "html": write_text_atomic(out / "index.html", client[:head_end] + inject + client[head_end:]),
        "viewer": write_text_atomic(out / "viewer.html", client),
    }
    return {"paths": paths, "frames": len(frames), "bytes": len(data)}
