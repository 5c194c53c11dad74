"""``membrane app``: the viser web app over a :class:`app.session.Session`.

The only modules that import viser are this one and :mod:`app.export`. The GUI reads the
session's results and never computes them: model changes go to :meth:`Session.set_model`
(background re-run, latest wins), and every frame is drawn from :meth:`Session.frame_view`
into handles created once and updated in place (``server.atomic()`` batches a frame's
updates), except the membrane, a vertex-coloured trimesh re-sent each frame (viser's simple
meshes have one colour; about 1 ms). All browser tabs share one state.

Scene (world = left camera frame, shown in metres): the reconstructed membrane in smooth
colours of its deflection or standard deviation (the colour bar in the panel gives the scale
in mm; ``error`` colours the held-out markers by their prediction's error), measured markers (green),
predicted markers (blue, the prediction made before the frame's update), held-out markers
(orange, their measured or true position with an error segment to the prediction),
markers not measured (grey) or rejected (red), the rim circle and membrane frame, and the
two cameras as frusta showing their current images, and the occlusion timeline (markers x
frames) below the membrane, which a click on jumps to that frame and marker.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import trimesh
import viser
import viser.uplot as uplot

from estimator import METHODS

from estimator import ModelParams

from .session import COLOR_BY, COORDINATES, ESTIMATES, OCCLUSION_CODES, Selection, Session

__all__ = ["MembraneApp", "serve"]

_M = 1e-3  # mm -> m for the scene
#: The occlusion timeline's colours, one per :data:`app.session.OCCLUSION_CODES`.
_OCCLUSION_RGB = np.array([(40, 170, 60), (200, 200, 200), (220, 30, 30), (245, 150, 40), (200, 0, 200)], np.uint8)
_TIMELINE_ROW_PX = 4                          # image rows per marker
_BAND = (2, 3)                                 # the deflection and frequency plots' +-2 sigma band series
#: In playback the panel's camera images are sent every this many frames, and those on the scene's
#: camera frusta (small in the view) every FRUSTUM_EVERY frames; all frames when scrubbing.
IMAGE_EVERY = 2
FRUSTUM_EVERY = 6
_TIMELINE_H_MM = 40.0                         # the timeline's height in the scene (its width: the membrane's diameter)


def _band_colors(n: int) -> list[tuple[int, int, int]]:
    """A perceptually ordered blue - white - red ramp (deflection) sampled at n bands."""
    out = []
    for i in range(n):
        s = i / (n - 1)
        if s < 0.5:
            a = s / 0.5
            c = (40 + a * 200, 90 + a * 150, 200 + a * 45)
        else:
            a = (s - 0.5) / 0.5
            c = (240 - a * 20, 240 - a * 180, 245 - a * 200)
        out.append(tuple(int(v) for v in c))
    return out


#: Colour maps (256 entries): diverging (blue - white - red) for the deflection, sequential
#: (pale yellow - orange - dark red) for sigma and errors.
_DIVERGING = np.array(_band_colors(256), np.uint8)
_SEQUENTIAL = np.array([(255 - 40 * s, 250 - 200 * s ** 0.8, 210 - 190 * s) for s in np.linspace(0, 1, 256)],
                       np.uint8)


def _colorbar(cmap: np.ndarray, lo: float, hi: float, label: str, width: int = 300) -> np.ndarray:
    """A colour bar image: the map's gradient with the ends, the middle and the unit written."""
    img = np.full((54, width, 3), 255, np.uint8)
    ramp = cmap[np.linspace(0, 255, width - 20).astype(int)]
    img[4:22, 10:width - 10] = ramp[None]
    for frac, val in ((0.0, lo), (0.5, 0.5 * (lo + hi)), (1.0, hi)):
        text = f"{val:+.2f}" if lo < 0 else f"{val:.2f}"
        x = int(10 + frac * (width - 20))
        (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
        cv2.putText(img, text, (int(np.clip(x - tw / 2, 0, width - tw)), 36), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (20, 20, 20), 1, cv2.LINE_AA)
    cv2.putText(img, label, (10, 50), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (60, 60, 60), 1, cv2.LINE_AA)
    return img


def _set_points(handle, points: np.ndarray) -> None:
    """A point cloud's points, not re-sent when it was empty and stays empty (most frames have no
    rejected marker and no B: each property update costs about 0.1 ms of serialisation)."""
    if points.shape[0] == 0 and handle.points.shape[0] == 0:
        return
    handle.points = points


def _rot_to_wxyz(R: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return (float(w), float(x), float(y), float(z))


def refuse_gui_value(handle, updates: dict) -> str | None:
    """Why a client's update of a GUI element is refused (None: it is acceptable).

    Checked before viser applies or broadcasts it: one value that cannot be serialised (an
    integer beyond 64 bits) or is not of the element's type would otherwise poison the shared
    state for every client. Only ``value`` may be updated; it must have the element's type,
    be finite, lie within the element's bounds and, for a dropdown, be one of its options.
    """
    label = getattr(handle, "label", None) or "a control"
    if set(updates) != {"value"}:
        return f"{label}: only its value can be changed, got {sorted(map(str, updates))}"
    v, current = updates["value"], handle._impl.value
    if isinstance(current, bool) or getattr(handle._impl, "is_button", False):
        return None if isinstance(v, bool) else f"{label}: expected true or false, got {v!r:.40}"
    if isinstance(current, (int, float)):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return f"{label}: expected a number, got {v!r:.40}"
        if not math.isfinite(v) or abs(v) > 1e15:
            return f"{label}: {v!r:.40} is not a usable number"
        lo, hi = getattr(handle, "min", None), getattr(handle, "max", None)
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            return f"{label}: {v:g} is outside [{lo if lo is not None else '-inf'}, {hi if hi is not None else 'inf'}]"
        return None
    if isinstance(current, str):
        if not isinstance(v, str) or len(v) > 10_000:
            return f"{label}: expected a short text, got {type(v).__name__}"
        options = getattr(handle, "options", None)
        if options is not None and v not in options:
            return f"{label}: {v!r:.40} is not one of {list(options)}"
        return None
    if isinstance(current, tuple):
        ok = isinstance(v, (list, tuple)) and len(v) == len(current) and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and abs(x) < 1e15 for x in v)
        return None if ok else f"{label}: expected {len(current)} finite numbers"
    return f"{label}: cannot be changed from a browser"


def guard_gui_messages(server: viser.ViserServer) -> None:
    """Put :func:`refuse_gui_value` in front of viser's handling of the clients' GUI updates:
    a refused update is dropped and its sender told why (a notification); an exception while
    applying one is reported to that client too. Every other client is unaffected."""
    from viser import _messages

    gui = server.gui
    handlers = gui._websock_interface._incoming_handlers.get(_messages.GuiUpdateMessage, [])
    original = gui._handle_gui_updates

    def tell(client_id, title: str, body: str) -> None:
        client = server.get_clients().get(client_id)
        if client is not None:
            try:
                client.add_notification(title, body, color="red", auto_close_seconds=8.0)
            except Exception:  # noqa: BLE001 - a client gone while we tell it: nothing to do
                pass

    async def guarded(client_id, message) -> None:
        handle = gui._gui_input_handle_from_uuid.get(getattr(message, "uuid", None))
        if handle is None:
            return                                   # unknown element: ignored, as viser does
        try:
            why = refuse_gui_value(handle, dict(message.updates))
        except Exception as e:  # noqa: BLE001 - a malformed message is refused, never raised
            why = f"malformed update ({type(e).__name__})"
        if why is not None:
            tell(client_id, "Value refused", why)
            return
        try:
            await original(client_id, message)
        except Exception as e:  # noqa: BLE001 - reported to the client that sent it
            tell(client_id, "Update failed", f"{type(e).__name__}: {e}")

    for i, cb in enumerate(handlers):
        if cb == original:
            handlers[i] = guarded
            return
    raise RuntimeError("viser's GUI update handler was not found: the app cannot guard its controls")


class _OneLineHandlerErrors(logging.Filter):
    """websockets logs "connection handler failed" with a full traceback when viser cannot read a
    client's frame (the client is dropped, correctly): one line instead, and at most one per
    ``every_s`` with a count of those left out, so a client cannot flood the server's log."""

    def __init__(self, every_s: float = 1.0):
        super().__init__()
        self.every_s, self.last, self.suppressed = every_s, -np.inf, 0
        self._lock = threading.Lock()

    def filter(self, record: logging.LogRecord) -> bool:
        if not (record.exc_info and record.exc_info[1] is not None and "connection handler failed" in record.msg):
            return True
        with self._lock:
            now = time.monotonic()
            if now - self.last < self.every_s:
                self.suppressed += 1
                return False
            e = record.exc_info[1]
            more = f" ({self.suppressed} more since the last such line)" if self.suppressed else ""
            self.last, self.suppressed = now, 0
        record.msg = (f"a client's message could not be read ({type(e).__name__}: {str(e)[:160]}); that client was "
                      f"dropped{more}")
        record.args, record.exc_info, record.exc_text = (), None, None
        return True


def quiet_malformed_frames(every_s: float = 1.0) -> _OneLineHandlerErrors:
    """Put :class:`_OneLineHandlerErrors` on the websockets server's logger (once)."""
    logger = logging.getLogger("websockets.server")
    for f in logger.filters:
        if isinstance(f, _OneLineHandlerErrors):
            return f
    f = _OneLineHandlerErrors(every_s)
    logger.addFilter(f)
    return f


def _reported(app, fn):
    """A GUI callback whose exceptions become a notification to the client that caused them
    (or to every client, for a change made by the server), never a traceback in the log."""
    def callback(event):
        try:
            return fn(event)
        except Exception as e:  # noqa: BLE001 - any failure is the sender's notification
            client = getattr(event, "client", None)
            targets = [client] if client is not None else list(app.server.get_clients().values())
            for c in targets:
                try:
                    c.add_notification("Action failed", f"{type(e).__name__}: {e}", color="red",
                                       auto_close_seconds=10.0)
                except Exception:  # noqa: BLE001 - a client gone meanwhile
                    pass
    return callback


class MembraneApp:
    """The scene and GUI for one session; :meth:`show` draws a frame."""

    def __init__(self, server: viser.ViserServer, session: Session, *, scene_images: bool = True,
                 headless: bool = False, save_dir=None):
        self.server, self.s = server, session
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
        from concurrent.futures import ThreadPoolExecutor

        self._decoder = ThreadPoolExecutor(max_workers=1, thread_name_prefix="membrane-decode")
        self._decoded: dict = {}
        server.gui.configure_theme(show_share_button=False, control_width="large")
        server.gui.main_panel.dock_right()
        self._scale_mm = max(2.0, float(np.nanmax(np.abs(session.measured))) if np.isfinite(session.measured).any() else 10.0)
        self._build_scene()
        self._build_gui()
        session.listeners.append(self._on_results)
        self.show(0)

    # ------------------------------------------------------------------- scene
    def _build_scene(self) -> None:
        sc, s = self.server.scene, self.s
        fr = s.frame
        sc.set_up_direction("-y")
        # the first view is framed on the membrane and its timeline (see frame_view_pose)
        pos, look, up = self.membrane_view_pose()
        self.server.initial_camera.position, self.server.initial_camera.look_at = pos, look
        self.server.initial_camera.up = up
        self.membrane = None                   # the vertex-coloured mesh, re-sent each frame (render_frame)
        self.mesh_vertices = np.zeros((0, 3), np.float32)   # what was sent last (viser units, m)
        ang = np.linspace(0, 2 * np.pi, 121)
        rim = fr.to_world(np.column_stack([fr.radius_mm * np.cos(ang), fr.radius_mm * np.sin(ang)]))
        sc.add_line_segments("/rim", np.stack([rim[:-1], rim[1:]], axis=1) * _M, colors=(30, 30, 30),
                             thickness=2.0, thickness_units="screen")
        sc.add_frame("/membrane_frame", wxyz=_rot_to_wxyz(fr.rotation().T), position=tuple(fr.center_mm * _M),
                     axes_length=0.02, axes_radius=0.0008)
        empty = np.zeros((0, 3), np.float32)
        self.pc = {name: sc.add_point_cloud(f"/markers/{name}", empty, colors=col, point_size=0.0025,
                                            point_shape="circle")
                   for name, col in (("measured", (30, 170, 60)), ("predicted", (40, 90, 230)),
                                     ("held_out", (245, 140, 20)), ("missing", (150, 150, 150)),
                                     ("rejected", (220, 30, 30)), ("b_predicted", (150, 40, 200)))}
        self.err_lines = sc.add_line_segments("/markers/errors", np.zeros((1, 2, 3), np.float32), colors=(245, 140, 20),
                                              thickness=2.0, thickness_units="screen")
        self.selected_pc = sc.add_point_cloud("/selected", empty, colors=(250, 0, 200), point_size=0.004,
                                              point_shape="diamond")
        # the occlusion timeline: markers (rows, 0 at the top) x frames (columns), below the membrane in
        # its plane; a click on it jumps to that frame and marker
        a = fr.radius_mm
        self._tl_center = np.array([0.0, -(a + 8.0 + 0.5 * _TIMELINE_H_MM)])          # membrane (x, y), mm
        self._tl_size = (2 * a, _TIMELINE_H_MM)
        self.timeline = sc.add_image("/timeline", self._timeline_image(), render_width=self._tl_size[0] * _M,
                                     render_height=self._tl_size[1] * _M, format="png",
                                     wxyz=_rot_to_wxyz(fr.rotation().T), position=tuple(fr.to_world(self._tl_center) * _M))
        self.timeline.on_click(_reported(self, self._on_timeline_click))
        self.tl_cursor = sc.add_line_segments("/timeline_cursor", self._cursor_points(0), colors=(0, 0, 0),
                                              thickness=2.0, thickness_units="screen")
        self.frusta = []
        cal = s.calibration                  # None for a tracks file: no cameras to draw
        cameras = () if cal is None else (("left", cal.K1, np.eye(3), np.zeros(3)),
                                           ("right", cal.K2, cal.R, cal.right_center))
        for name, K, R, c in cameras:
            w, h = cal.image_size
            fov = 2 * np.arctan(0.5 * h / K[1, 1])
            self.frusta.append(sc.add_camera_frustum(f"/cameras/{name}", fov=float(fov), aspect=w / h, scale=0.03,
                                                     thickness=1.5, thickness_units="screen",
                                                     wxyz=_rot_to_wxyz(R.T), position=tuple(c * _M),
                                                     color=(60, 60, 60)))

    def membrane_view_pose(self):
        """A camera pose ``(position, look_at, up)`` (world, m) that frames the membrane and the
        timeline below it: on the cameras' side of the membrane, 20 degrees off its normal, far
        enough that both fill about two thirds of a 50-degree view."""
        fr = self.s.frame
        a = fr.radius_mm
        target = fr.to_world(np.array([0.0, -0.5 * (8.0 + _TIMELINE_H_MM)]))
        R = fr.rotation()
        n = R[2] if R[2] @ (np.zeros(3) - fr.center_mm) > 0 else -R[2]     # towards the stereo pair
        dist = 1.5 * (a + 0.5 * (8.0 + _TIMELINE_H_MM)) / math.tan(math.radians(25.0))
        view = math.cos(math.radians(20.0)) * n - math.sin(math.radians(20.0)) * R[1]
        return tuple((target + dist * view) * _M), tuple(target * _M), (0.0, -1.0, 0.0)

    def _set_view(self, event, which: str) -> None:
        """Move the clicking client's camera: framed on the membrane, through the left camera, or
        squarely onto the timeline."""
        client = getattr(event, "client", None)
        clients = [client] if client is not None else list(self.server.get_clients().values())
        fr, cal = self.s.frame, self.s.calibration
        if which == "membrane":
            pos, look, up = self.membrane_view_pose()
            fov = math.radians(50.0)
        elif which == "left":
            pos, look, up = (0.0, 0.0, 0.0), tuple(fr.center_mm * _M), (0.0, -1.0, 0.0)
            # a tracks file has no calibration: the world origin (its left camera), a 50-degree view
            fov = (float(2 * np.arctan(0.5 * cal.image_size[1] / cal.K1[1, 1])) if cal is not None
                   else math.radians(50.0))
        else:
            R = fr.rotation()
            n = R[2] if R[2] @ (np.zeros(3) - fr.center_mm) > 0 else -R[2]
            c = fr.to_world(self._tl_center)
            pos, look, up = tuple((c + 180.0 * n) * _M), tuple(c * _M), tuple(R[1] * (1 if n @ R[2] > 0 else -1))
            fov = math.radians(50.0)
        for cl in clients:
            with cl.atomic():
                cl.camera.fov = fov
                cl.camera.up_direction = up
                cl.camera.position = pos
                cl.camera.look_at = look

    def color_scale(self):
        """``(colour map, low, high, label)`` of the current colouring: the deflection on a fixed
        symmetric scale (the largest measured deflection), sigma from 0 to its 99th percentile
        at the markers over the run, the held-out markers' error from 0 to its 99th percentile.
        Computed once per colouring and model (every frame asks for it)."""
        current = self.s.current
        cached = getattr(self, "_scale_cache", None)
        if cached is None or cached[0] != self._color_by or cached[1] is not current:
            self._scale_cache = cached = (self._color_by, current, self._color_scale())
        return cached[2]

    def _color_scale(self):
        if self._color_by == "deflection":
            return _DIVERGING, -self._scale_mm, self._scale_mm, "deflection along the normal [mm]"
        run = self.s.current.run
        late = self.s.t > self.s.t[0] + min(1.0, 0.3 * (self.s.t[-1] - self.s.t[0]))
        if self._color_by == "std":
            hi = float(np.nanpercentile(run.prior_std_mm[late], 99)) if late.any() else 1.0
            return _SEQUENTIAL, 0.0, max(hi, 1e-3), "standard deviation of the deflection [mm]"
        ref = self.s.truth_deflection if self.s.truth_deflection is not None else self.s.measured
        held = ~self.s.current.is_measurement
        e = np.abs(run.prior_mm - ref)[late][:, held]
        hi = float(np.nanpercentile(e, 99)) if np.isfinite(e).any() else 1.0
        what = "truth" if self.s.truth_deflection is not None else "measurement"
        return _SEQUENTIAL, 0.0, max(hi, 0.05), f"held-out markers: |prediction - {what}| [mm]"

    def _update_colorbar(self) -> None:
        if hasattr(self, "g_colorbar"):
            cmap, lo, hi, label = self.color_scale()
            self.g_colorbar.image = _colorbar(cmap, lo, hi, label)

    def _timeline_image(self) -> np.ndarray:
        """The occlusion timeline as an RGB image: one column per frame, ``_TIMELINE_ROW_PX`` rows
        per marker (marker 0 at the top)."""
        code = self.s.occlusion_states()                     # (F, M)
        img = _OCCLUSION_RGB[code.T]                          # (M, F, 3)
        return np.ascontiguousarray(np.repeat(img, _TIMELINE_ROW_PX, axis=0))

    def _cursor_points(self, k: int) -> np.ndarray:
        """The current frame's vertical line across the timeline (world, m), lifted off it."""
        fr, F = self.s.frame, self.s.n_frames
        x = self._tl_center[0] + self._tl_size[0] * ((k + 0.5) / F - 0.5)
        y0, y1 = self._tl_center[1] - 0.5 * self._tl_size[1], self._tl_center[1] + 0.5 * self._tl_size[1]
        ends = fr.to_world(np.array([[x, y0], [x, y1]]), 0.3)
        return (ends[None] * _M).astype(np.float32)

    def timeline_cell(self, point_mm) -> tuple[int, int] | None:
        """``(frame, marker)`` under a world point (mm) on the timeline, or None outside it. The
        image's top row is marker 0: image rows run along the frame's -y (viser draws an image
        with its first row at the top, +y of its plane)."""
        xy, _ = self.s.frame.to_membrane(np.asarray(point_mm, float))
        u = (xy[0] - self._tl_center[0]) / self._tl_size[0] + 0.5
        v = 0.5 - (xy[1] - self._tl_center[1]) / self._tl_size[1]
        if not (0 <= u < 1 and 0 <= v < 1):
            return None
        return int(u * self.s.n_frames), int(v * self.s.n_markers)

    def _on_timeline_click(self, event) -> None:
        o = np.asarray(event.ray_origin, float) / _M
        d = np.asarray(event.ray_direction, float)
        fr = self.s.frame
        denom = d @ fr.normal
        if abs(denom) < 1e-9:
            return
        p = o + ((fr.center_mm - o) @ fr.normal) / denom * d
        cell = self.timeline_cell(p)
        if cell is None:
            return
        k, m = cell
        if int(self.g_marker.value) != m:
            self.g_marker.value = m              # its callback selects the marker and plots it
        else:
            self._select_marker(m)               # (an unchanged value calls no callback)
        self.show(k)

    def _step_occlusion(self, direction: int) -> None:
        marker = self.selected_marker if bool(self.g_occ_marker.value) else None
        k = self.s.next_occlusion(self.frame, direction, marker=marker)
        if k is None:
            self.g_occ_status.content = "no further occlusion " + ("after" if direction > 0 else "before") + \
                f" frame {self.frame}" + (f" for marker {marker}" if marker is not None else "")
            return
        self.g_occ_status.content = f"occlusion at frame {k} (t = {self.s.t[k]:.3f} s)"
        self.show(k)

    def _occlusion_md(self) -> str:
        rows = self.s.occlusion_stats()
        worst = sorted(rows, key=lambda r: r["measured"])[:8]
        lines = ["| marker | measured | occlusions | longest (s) | rejected | hidden, measured |",
                 "| ---: | ---: | ---: | ---: | ---: | ---: |"]
        lines += [f"| {r['marker']} | {100 * r['measured']:.0f} % | {r['occlusions']} | {r['longest_s']:.2f} | "
                  f"{r['rejected']} | {r['hidden_measured']} |" for r in worst]
        legend = ", ".join(f"{name}: rgb{tuple(int(c) for c in rgb)}" for name, rgb in zip(OCCLUSION_CODES, _OCCLUSION_RGB))
        return ("**Occlusions** (the 8 markers measured least; the timeline below the membrane: markers "
                "top to bottom, time left to right, click it to jump)\n\n" + "\n".join(lines) + f"\n\n{legend}")

    # --------------------------------------------------------------------- GUI
    def _build_gui(self) -> None:
        gui, s = self.server.gui, self.s
        F = s.n_frames
        with gui.add_folder("Playback"):
            self.g_frame = gui.add_slider("Frame", min=0, max=F - 1, step=1, initial_value=0)
            self.g_play = gui.add_checkbox("Play", initial_value=False)
            self.g_speed = gui.add_slider("Speed", min=0.1, max=2.0, step=0.1, initial_value=1.0)
            with gui.add_folder("Step", expand_by_default=False):
                b1 = gui.add_button("Previous frame")
                b2 = gui.add_button("Next frame")
            self.g_time = gui.add_markdown("")
        with gui.add_folder("Occlusions", expand_by_default=False):
            self.g_occ_marker = gui.add_checkbox("Only the plotted marker", initial_value=False)
            self.g_prev_occ = gui.add_button("Previous occlusion")
            self.g_next_occ = gui.add_button("Next occlusion")
            self.g_occ_status = gui.add_markdown("")
            self.g_occ_stats = gui.add_markdown(self._occlusion_md())
        self.g_prev_occ.on_click(_reported(self, lambda _: self._step_occlusion(-1)))
        self.g_next_occ.on_click(_reported(self, lambda _: self._step_occlusion(1)))
        b1.on_click(_reported(self, lambda _: self.show(self.frame - 1)))
        b2.on_click(_reported(self, lambda _: self.show(self.frame + 1)))
        self.g_frame.on_update(_reported(
            self, lambda _: None if self._suppress else self.show(int(self.g_frame.value))))
        self.g_play.on_update(_reported(self, lambda _: self._set_playing(bool(self.g_play.value))))
        p, sel = s.model, s.selection
        with gui.add_folder("Model"):
            self.g_M = gui.add_number("M (radial modes)", initial_value=p.M, min=1, max=12, step=1)
            self.g_N = gui.add_number("N (angular order)", initial_value=p.N, min=0, max=12, step=1)
            self.g_mu = gui.add_slider("mu", min=50.0, max=5000.0, step=10.0, initial_value=p.mu)
            self.g_d = gui.add_slider("d", min=0.0, max=2.0, step=0.01, initial_value=p.d)
            self.g_rho = gui.add_slider("rho", min=0.01, max=0.5, step=0.01, initial_value=p.rho)
            self.g_omega = gui.add_slider("omega (Hz)", min=0.2, max=3.0, step=0.001,
                                          initial_value=float(np.clip(p.omega / (2 * np.pi), 0.2, 3.0)))
            self.g_ntp = gui.add_number("N_TP (harmonics)", initial_value=p.n_tp, min=0, max=15, step=1)
            self.g_nte = gui.add_number("N_TE (excitation shapes)", initial_value=p.n_te, min=1, max=10, step=1)
            self.g_sw = gui.add_number("sigma_w", initial_value=p.sigma_w, min=0.0, max=1e6, step=0.1)
            self.g_sv = gui.add_number("sigma_v (mm)", initial_value=p.sigma_v_mm, min=0.001, max=100.0, step=0.05)
            self.g_st = gui.add_number("sigma_theta", initial_value=p.sigma_theta, min=0.0, max=1e6, step=0.1)
            self.g_method = gui.add_dropdown("Excitation method", options=METHODS, initial_value=p.method)
            self.g_nmeas = gui.add_number("Measurement points", initial_value=sel.n_measurement, min=1,
                                          max=s.n_markers, step=1)
            self.g_seed = gui.add_number("Selection seed", initial_value=sel.seed, min=0, max=2**31 - 1, step=1)
            self.g_progress = gui.add_progress_bar(100.0, animated=False)
            self.g_status = gui.add_markdown("model ready")
            with gui.add_folder("Fit to the data"):
                self.g_fit = gui.add_button("Fit mu, d, noise and omega",
                                            hint="maximum-likelihood fit on the cached measurements, in the background")
                # held-out markers by default: a recording's tracks have errors correlated in time, and the
                # innovation likelihood then prefers a soft membrane that follows them (README, "Which fit
                # objective")
                self.g_fit_objective = gui.add_dropdown("Objective", options=("held-out-markers", "innovations"),
                                                        initial_value="held-out-markers")
                self.g_undo = gui.add_button("Undo fit", disabled=True)
                self.g_apply_fit = gui.add_button("Apply the fit anyway", disabled=True,
                                                  hint="a fit that predicts held-out markers worse than its start is "
                                                       "not applied unless you apply it")
                self.g_fit_status = gui.add_markdown("")
                self.g_save = gui.add_button("Save model", disabled=self.save_dir is None,
                                             hint="write the current model as fitted.json (what run --params reads) "
                                                  "into the folder given by membrane app --save-dir")
                self.g_save_status = gui.add_markdown("" if self.save_dir is not None else
                                                      "saving is off: start the app with --save-dir FOLDER")
        self.g_save.on_click(_reported(self, self._on_save))
        self.g_fit.on_click(_reported(self, self._on_fit))
        self.g_undo.on_click(_reported(self, self._on_undo))
        self.g_apply_fit.on_click(_reported(self, self._on_apply_fit))
        for h in (self.g_M, self.g_N, self.g_mu, self.g_d, self.g_rho, self.g_omega, self.g_ntp, self.g_nte, self.g_sw,
                  self.g_sv, self.g_st, self.g_method, self.g_nmeas, self.g_seed):
            h.on_update(_reported(self, self._on_model_change))
        with gui.add_folder("View"):
            with gui.add_folder("Camera", expand_by_default=False):
                self.g_view_membrane = gui.add_button("Frame the membrane")
                self.g_view_left = gui.add_button("Look through the left camera")
                self.g_view_timeline = gui.add_button("Look at the timeline")
            self.g_color = gui.add_dropdown("Colour by", options=COLOR_BY, initial_value=COLOR_BY[0],
                                            hint="the membrane's deflection or sigma, or the held-out markers' error")
            cmap, lo, hi, label = self.color_scale()
            self.g_colorbar = gui.add_image(_colorbar(cmap, lo, hi, label), label="scale", format="png")
            self.g_exaggerate = gui.add_slider("Exaggerate deflection x", min=1.0, max=50.0, step=1.0,
                                               initial_value=1.0, hint="scales the deflection of the membrane and "
                                                                       "of every marker alike (display only)")
            self.g_estimate = gui.add_dropdown("Estimate", options=ESTIMATES, initial_value=ESTIMATES[0],
                                               hint="filtered: from the frames so far; smoothed (RTS): from all frames")
            self.g_marker = gui.add_slider("Plotted marker", min=0, max=s.n_markers - 1, step=1,
                                           initial_value=self.selected_marker)
        self.g_view_membrane.on_click(_reported(self, lambda e: self._set_view(e, "membrane")))
        self.g_view_left.on_click(_reported(self, lambda e: self._set_view(e, "left")))
        self.g_view_timeline.on_click(_reported(self, lambda e: self._set_view(e, "timeline")))
        self.g_color.on_update(_reported(self, lambda _: self._recolor()))
        self.g_estimate.on_update(_reported(self, self._on_estimate))
        self.g_exaggerate.on_update(_reported(self, lambda _: self.show(self.frame)))
        self.g_marker.on_update(_reported(self, lambda _: self._select_marker(int(self.g_marker.value))))
        with gui.add_folder("Compare (A/B)", expand_by_default=False):
            self.g_pin = gui.add_button("Pin the current model as B",
                                        hint="B's predictions stay in the scene (purple), the plot and the metrics "
                                             "while you change the model (A)")
            self.g_unpin = gui.add_button("Clear B", disabled=True)
            self.g_ab = gui.add_markdown("")
        self.g_pin.on_click(_reported(self, lambda _: self._pin_b(True)))
        self.g_unpin.on_click(_reported(self, lambda _: self._pin_b(False)))
        with gui.add_folder("Export", expand_by_default=False):
            self.g_export_every = gui.add_number("Every n-th frame", initial_value=4, min=1, max=100, step=1)
            self.g_export = gui.add_button("Export playback", hint="a viser scene recording and a static HTML page "
                                                                   "that opens offline (the 3-D scene only: no panel)")
            self.g_export_status = gui.add_markdown("")
        self.g_export.on_click(_reported(self, self._on_export))
        with gui.add_folder("Images"):
            if s.has_images:
                w, h = s.calibration.image_size
                blank = np.zeros((h, w, 3), np.uint8)
                self.g_left = gui.add_image(blank, label="left", format="jpeg", jpeg_quality=85)
                self.g_right = gui.add_image(blank, label="right", format="jpeg", jpeg_quality=85)
            else:          # a tracks file: 3-D positions only
                self.g_left = self.g_right = None
                gui.add_markdown(f"No images: `{s.source.name}` is a tracks file (the markers' 3-D positions "
                                 "only). The membrane, the markers, the plots and the timeline come from them.")
        with gui.add_folder("Plots"):
            # the x axis in seconds (not clock times) and the y range from the data that exist: uPlot
            # cannot range a series that is NaN throughout (no B pinned, no respiratory series), and
            # then draws no line at all
            self.g_coordinate = gui.add_dropdown("Plotted coordinate", options=COORDINATES, initial_value="deflection",
                                                 hint="a marker's deflection along the normal, or its world (left "
                                                      "camera) x, y or z: measured and true positions move "
                                                      "sideways too, the membrane model's only along the normal")
            self.g_coordinate.on_update(_reported(self, self._on_coordinate))
            data = self._plot_data()
            self.g_plot = gui.add_uplot(data, self._plot_series(), title="deflection [mm]", aspect=1.6,
                                        scales=_scales(data, _BAND), bands=(uplot.Band(series=_BAND,
                                                                                fill="rgba(0,0,255,0.12)"),))
            data = self._err_data()
            self.g_err = gui.add_uplot(data, (uplot.Series(label="t [s]"),
                                              uplot.Series(label="|prior - reference|", stroke="red", width=1)),
                                       title="error [mm]", aspect=2.2, scales=_scales(data))
            data = self._freq_data()
            self.g_freq = gui.add_uplot(data, self._freq_series(), title="excitation frequency [Hz]",
                                        aspect=2.2, scales=_scales(data, _BAND), bands=(uplot.Band(series=_BAND,
                                                                                            fill="rgba(128,0,128,0.15)"),))
            data = self._nis_data()
            self.g_nis = gui.add_uplot(data, (
                uplot.Series(label="t [s]"), uplot.Series(label="NIS / m", stroke="black", width=1),
                uplot.Series(label="chi2 2.5 %", stroke="rgba(0,128,0,0.4)", width=1),
                uplot.Series(label="chi2 97.5 %", stroke="rgba(0,128,0,0.4)", width=1)),
                title="innovations: NIS per measurement, and its 95 % band", aspect=2.2, scales=_scales(data),
                bands=(uplot.Band(series=(3, 2), fill="rgba(0,128,0,0.12)"),))
            self.g_metrics = gui.add_markdown(self._metrics_md())

    # ------------------------------------------------------------- callbacks
    def _model_from_gui(self) -> tuple[ModelParams, Selection]:
        def as_int(h, name):
            v = h.value
            if v is None or not np.isfinite(v) or float(v) != int(v):
                raise ValueError(f"{name} must be a whole number, got {v!r}")
            return int(v)

        def as_float(h, name):
            v = h.value
            if v is None or not np.isfinite(float(v)):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
            return float(v)

        model = self.s.model.with_method(str(self.g_method.value)).replace(
            M=as_int(self.g_M, "M"), N=as_int(self.g_N, "N"), mu=as_float(self.g_mu, "mu"), d=as_float(self.g_d, "d"),
            rho=as_float(self.g_rho, "rho"), omega=2 * np.pi * as_float(self.g_omega, "omega"),
            n_tp=as_int(self.g_ntp, "N_TP"), n_te=as_int(self.g_nte, "N_TE"), sigma_w=as_float(self.g_sw, "sigma_w"),
            sigma_v_mm=as_float(self.g_sv, "sigma_v"), sigma_theta=as_float(self.g_st, "sigma_theta"))
        if abs(model.omega - self.s.model.omega) > 1e-9 * model.omega:
            model = model.replace(acquire_s=None)          # a frequency set by hand is not searched for again
        return model, Selection(as_int(self.g_nmeas, "measurement points"), as_int(self.g_seed, "seed"))

    def _on_fit(self, event) -> None:
        self._fitting = True           # before the fit starts: its results may arrive at once
        try:
            self.s.fit(objective=str(self.g_fit_objective.value))
        except ValueError as e:
            self._fitting = False
            self.g_fit_status.content = f"**cannot fit:** {e}"
            return
        self.g_status.content = "fitting ..."
        threading.Thread(target=self._watch_progress, daemon=True).start()

    def _on_save(self, event) -> None:
        """The current model into ``save_dir/fitted.json``, atomically (a client cannot choose the path)."""
        if self.save_dir is None:
            self.g_save_status.content = "saving is off: start the app with --save-dir FOLDER"
            return
        out = self.s.save_model(Path(self.save_dir) / "fitted.json")
        self.g_save_status.content = f"wrote `{out}` (membrane run ... --params {out.name} reads it)"

    def _on_apply_fit(self, event) -> None:
        self._fitting = True
        if not self.s.apply_pending_fit():
            self._fitting = False
        self.g_apply_fit.disabled = True
        self.g_undo.disabled = self.s.previous_model is None

    def _on_undo(self, event) -> None:
        self._fitting = True            # the widgets follow the restored model when it is installed (set
        if self.s.undo_fit() is None:   # before: the re-run of a short recording may finish at once)
            self._fitting = False
        else:
            self.g_undo.disabled = True
            self.g_fit_status.content = "previous values restored"
            threading.Thread(target=self._watch_progress, daemon=True).start()

    def _on_export(self, event) -> None:
        """Export the playback in the background (app.export); the page is then downloaded by the
        client that asked, and the files stay in :attr:`export_root` (``membrane-exports/`` of the
        folder the app was started in)."""
        every = int(self.g_export_every.value)
        client = getattr(event, "client", None)
        lock = self.__dict__.setdefault("_export_lock", threading.Lock())
        if not lock.acquire(blocking=False):             # one export at a time per server
            raise ValueError("an export is already running on this server; wait for it to finish")
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = Path(self.export_root) / f"{self.s.name}-{stamp}"
        n = 1
        while out.exists():
            n += 1
            out = Path(self.export_root) / f"{self.s.name}-{stamp}-{n}"
        self.g_export_status.content = f"exporting every {every}th frame to `{out}` ..."

        def work():
            from .export import export_playback

            try:
                res = export_playback(self.s, out, every=every, color_by=self._color_by,
                                      exaggerate=float(self.g_exaggerate.value))
            except Exception as e:  # noqa: BLE001 - reported in the panel, the app keeps serving
                self.g_export_status.content = f"**export failed:** {type(e).__name__}: {e}"
                return
            finally:
                lock.release()
            removed = _prune_exports(Path(self.export_root), self.s.name, keep=MAX_EXPORTS)
            if removed:
                self.s.log(f"removed {removed} older export(s) from {self.export_root} (the newest {MAX_EXPORTS} are "
                           "kept)")
            self.last_export = res
            self.g_export_status.content = (f"exported {res['frames']} frames ({res['bytes'] / 1e6:.1f} MB) to "
                                            f"`{res['paths']['html']}` (opens offline) and `{res['paths']['viser']}`")
            if client is not None:
                try:
                    client.send_file_download("membrane-playback.html", res["paths"]["html"].read_bytes())
                except Exception:  # noqa: BLE001 - the client left meanwhile: the files remain
                    pass

        threading.Thread(target=work, daemon=True, name="membrane-export").start()

    def _pin_b(self, on: bool) -> None:
        """A/B: pin the current model as B (its run and metrics are kept as they are), or clear it."""
        self.b_model = self.s.current if on else None
        self.g_unpin.disabled = not on
        if on:
            p = self.b_model.model
            self.g_ab.content = (f"B: M={p.M}, N={p.N}, mu={p.mu:g}, d={p.d:g}, sigma_v={p.sigma_v_mm:g} mm; change "
                                 "the model to compare it (A) with B")
        else:
            self.g_ab.content = ""
        self.g_metrics.content = self._metrics_md()
        self._refresh_plots()
        self.show(self.frame)

    def _on_estimate(self, event) -> None:
        self._estimate = str(self.g_estimate.value)
        if self._estimate == "smoothed":
            try:
                if self.s.smoothed(wait=False) is None:
                    self.g_status.content = "smoothing over all frames ..."
                    return                      # drawn when it is ready (the session's listeners)
            except ValueError as e:
                self._estimate = "filtered"
                targets = [event.client] if getattr(event, "client", None) is not None else \
                    self.server.get_clients().values()
                for c in targets:
                    c.add_notification("Cannot smooth", str(e), color="yellow", auto_close_seconds=8.0)
        self._refresh_plots()
        self.show(self.frame)

    def _sync_widgets(self) -> None:
        """The model's widgets show the session's model (after a fit or an undo), without
        triggering a re-run."""
        p, sel = self.s.model, self.s.selection
        self._syncing = True
        try:
            for h, v in ((self.g_M, p.M), (self.g_N, p.N), (self.g_ntp, p.n_tp), (self.g_nte, p.n_te),
                         (self.g_sw, p.sigma_w), (self.g_sv, p.sigma_v_mm), (self.g_st, p.sigma_theta),
                         (self.g_method, p.method), (self.g_nmeas, sel.n_measurement), (self.g_seed, sel.seed)):
                h.value = v
            for h, v in ((self.g_mu, p.mu), (self.g_d, p.d), (self.g_rho, p.rho), (self.g_omega, p.omega / (2 * np.pi))):
                h.value = float(np.clip(v, h.min, h.max))    # a slider shows its end when the value is beyond it
        finally:
            self._syncing = False

    def _on_model_change(self, event) -> None:
        if self._syncing:
            return
        try:
            model, selection = self._model_from_gui()
            self.s.set_model(model, selection)
        except Exception as e:  # noqa: BLE001 - any refusal is the sender's notification, not a traceback
            self.g_status.content = f"**invalid, last valid model kept:** {e}"
            targets = [event.client] if getattr(event, "client", None) is not None else self.server.get_clients().values()
            for c in targets:
                c.add_notification("Invalid model", str(e), color="red", auto_close_seconds=8.0)
            return
        self.g_status.content = "re-running the estimator ..."
        threading.Thread(target=self._watch_progress, daemon=True).start()

    def _watch_progress(self) -> None:
        while self.s.busy:
            self.g_progress.value = 100.0 * self.s.progress
            if getattr(self, "_fitting", False):
                self.g_fit_status.content = self.s.fit_status
            time.sleep(0.05)

    def _on_results(self, generation: int, error: str | None = None) -> None:
        self.g_progress.value = 100.0
        if error is not None:
            if getattr(self, "_fitting", False):
                self._fitting = False
                self.g_fit_status.content = self.s.fit_status
            self.g_status.content = f"**the re-run failed, last valid model kept:** {error}"
            for c in self.server.get_clients().values():
                c.add_notification("Model failed", error, color="red", auto_close_seconds=10.0)
            return
        if getattr(self, "_fitting", False):
            self._fitting = False
            self._sync_widgets()
            pending = self.s.pending_fit is not None
            self.g_fit_status.content = (self.s.fit_status if (self.s.previous_model is not None or pending)
                                         else "previous values restored")
            self.g_undo.disabled = self.s.previous_model is None
            self.g_apply_fit.disabled = not pending
        p, sel = self.s.model, self.s.selection
        self.g_status.content = (f"model ready (run {generation}): M={p.M}, N={p.N}, method {p.method}, "
                                 f"{sel.n_measurement} measurement points")
        self.g_metrics.content = self._metrics_md()
        self.timeline.image = self._timeline_image()          # gate rejections and held-out markers change
        self._update_colorbar()
        self.g_occ_stats.content = self._occlusion_md()
        self._refresh_plots()
        self.show(self.frame)

    def _on_membrane_click(self, event) -> None:
        xy = self.s.membrane_point(np.asarray(event.ray_origin) / _M, event.ray_direction)
        if xy is None:
            return
        self.selected_point = xy
        self._refresh_plots()
        self.show(self.frame)

    def _select_marker(self, m: int) -> None:
        self.selected_marker = int(np.clip(m, 0, self.s.n_markers - 1))
        self.selected_point = None
        self._refresh_plots()

    def _recolor(self) -> None:
        self._color_by = str(self.g_color.value)
        self._update_colorbar()
        self.show(self.frame)

    def _set_playing(self, on: bool) -> None:
        if on and not self.playing:
            self.playing = True
            threading.Thread(target=self._play_loop, daemon=True).start()
        elif not on:
            self.playing = False

    def _play_loop(self) -> None:
        fps = self.s.fps
        next_t = time.perf_counter()
        while self.playing:
            self.show((self.frame + 1) % self.s.n_frames)
            next_t += 1.0 / (fps * max(float(self.g_speed.value), 1e-3))
            time.sleep(max(0.0, next_t - time.perf_counter()))

    # ------------------------------------------------------------------- drawing
    def _plot_series(self):
        return (uplot.Series(label="t [s]"),
                uplot.Series(label="measured", stroke="gray", width=0, points=uplot.Series_Points(show=True, size=3)),
                uplot.Series(label="prior + 2 sigma", stroke="rgba(0,0,255,0.3)", width=1),
                uplot.Series(label="prior - 2 sigma", stroke="rgba(0,0,255,0.3)", width=1),
                uplot.Series(label="now", stroke="red", width=0, points=uplot.Series_Points(show=True, size=9)),
                uplot.Series(label="prior", stroke="blue", width=1),
                uplot.Series(label="posterior", stroke="green", width=1),
                uplot.Series(label="truth", stroke="black", width=1),
                uplot.Series(label="smoothed", stroke="orange", width=1),
                uplot.Series(label="B prior", stroke="rgb(150,40,200)", width=1, dash=[4, 3]),
                uplot.Series(label="not locked", stroke="rgb(235,195,30)", width=6))

    def _plot_data(self):
        s = self.s
        nan = np.full(s.n_frames, np.nan)
        now = nan.copy()
        k = int(np.clip(self.frame, 0, s.n_frames - 1))
        if self.selected_point is not None:
            ps = s.point_series(self.selected_point)
            now[k] = ps.mean[k]
            band = (nan, nan) if ps.std is None else (ps.mean + 2 * ps.std, ps.mean - 2 * ps.std)
            data = (ps.t, nan, *band, now, nan, ps.mean, nan, nan, nan)
        else:
            d = s.marker_coordinate_series(self.selected_marker, self._coordinate)
            now[k] = d.prior[k]
            b = nan if self.b_model is None else s.model_coordinate(
                self.selected_marker, self.b_model.run.prior_mm[:, self.selected_marker], self._coordinate)
            data = (d.t, d.measured, d.prior + 2 * d.prior_std, d.prior - 2 * d.prior_std, now, d.prior, d.posterior,
                    nan if d.truth is None else d.truth, nan if d.smoothed is None else d.smoothed, b)
        return (*data, self._unlocked_band(data))

    def _on_coordinate(self, event) -> None:
        value = str(self.g_coordinate.value)
        if value not in COORDINATES:
            raise ValueError(f"coordinate must be one of {COORDINATES}, got {value!r}")
        self._coordinate = value
        self.g_plot.title = ("deflection [mm]" if value == "deflection" else
                             f"{value} [mm] (world; selected marker)")
        self._refresh_plots()

    def _unlocked_band(self, data) -> np.ndarray:
        """The frames where the estimator is not locked (:func:`estimator.horizon.locked_frames`: its
        predictions ahead there are the fallback), as a thick yellow line along the bottom of the plot;
        NaN (no line) where it is locked."""
        locked = self.s.current.run.locked
        n = np.asarray(data[0]).size
        if locked is None or locked.shape != (n,):
            return np.full(n, np.nan)
        lo, _ = _y_range(data, _BAND)
        return np.where(locked, np.nan, lo)

    def _freq_series(self):
        return (uplot.Series(label="t [s]"), uplot.Series(label="cardiac", stroke="purple", width=1),
                uplot.Series(label="+ 2 sigma", stroke="rgba(128,0,128,0.3)", width=1),
                uplot.Series(label="- 2 sigma", stroke="rgba(128,0,128,0.3)", width=1),
                uplot.Series(label="respiratory", stroke="teal", width=1))

    def _freq_data(self):
        run = self.s.current.run
        f, sd = run.omega_hz, run.omega_std_hz
        resp = f[:, 1] if f.shape[1] > 1 else np.full(f.shape[0], np.nan)
        return (run.t, f[:, 0], f[:, 0] + 2 * sd[:, 0], f[:, 0] - 2 * sd[:, 0], resp)

    def _nis_data(self):
        """NIS per measurement of each update, with the 95 % interval a consistent filter's would
        lie in (chi2 with m degrees of freedom, over m), frame by frame."""
        from scipy.special import chdtri       # chi2's quantiles (scipy.stats takes a second to import)

        run = self.s.current.run
        m = run.used.sum(axis=1).astype(float)
        ok = (m > 0) & np.isfinite(run.nis)
        ratio = np.where(ok, run.nis / np.maximum(m, 1), np.nan)
        lo = np.where(ok, chdtri(np.maximum(m, 1), 0.975) / np.maximum(m, 1), np.nan)
        hi = np.where(ok, chdtri(np.maximum(m, 1), 0.025) / np.maximum(m, 1), np.nan)
        return (run.t, ratio, lo, hi)

    def _err_data(self):
        s = self.s
        d = s.marker_series(self.selected_marker)
        ref = d.measured if d.truth is None else d.truth
        return (d.t, np.abs(d.prior - ref))

    def _refresh_plots(self) -> None:
        _set_plot(self.g_plot, self._plot_data(), _BAND)
        _set_plot(self.g_err, self._err_data())
        _set_plot(self.g_freq, self._freq_data(), _BAND)
        if hasattr(self, "g_nis"):
            _set_plot(self.g_nis, self._nis_data())
        self._plot_frame = self.frame

    def _metrics_md(self) -> str:
        m = self.s.current.metrics
        f = lambda x: "n/a" if x is None else f"{x:.3f}"  # noqa: E731
        pct = lambda x: "n/a" if x is None else f"{100 * x:.0f} %"  # noqa: E731
        text = (f"**Metrics**: `membrane evaluate --skip {m.skip_s:.1f}`'s, against the {m.reference} "
                f"(deflections along the membrane's normal, in the vision's frame)\n\n"
                f"- held-out, one frame ahead: mean {f(m.held_out.mean)} mm, max {f(m.held_out.max)} mm\n"
                f"- held-out, 100 ms ahead: mean {f(m.held_out_100ms.mean)} mm\n"
                f"- measurement points: mean {f(m.measurement.mean)} mm, max {f(m.measurement.max)} mm\n"
                f"- held-out errors within one predicted sigma: {pct(m.within_1sigma)} (68 % is honest)\n"
                f"- measurements used per frame: {m.available_per_frame:.1f}")
        if m.held_out_3d is not None:
            text += (f"\n- held-out, one frame ahead, as 3-D distance to the true position (frame and in-plane "
                     f"errors included): mean {f(m.held_out_3d.mean)} mm, max {f(m.held_out_3d.max)} mm")
        if getattr(self, "b_model", None) is not None:
            b = self.b_model.metrics
            text += (f"\n\n**B (pinned)**: held-out one frame ahead mean {f(b.held_out.mean)} mm, max "
                     f"{f(b.held_out.max)} mm; 100 ms ahead {f(b.held_out_100ms.mean)} mm; within one sigma "
                     f"{pct(b.within_1sigma)}")
        return text

    def _overlay(self, img: np.ndarray, side: int, k: int) -> np.ndarray:
        ft = self.s.frame_tracks[k]
        out = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
        pred = ft.predicted_left if side == 0 else ft.predicted_right
        meas = ft.uv_left if side == 0 else ft.uv_right
        pred_ok, meas_ok = np.isfinite(pred).all(axis=1), np.isfinite(meas).all(axis=1)   # once, not per marker
        p_int = np.rint(np.where(pred_ok[:, None], pred, 0)).astype(int).tolist()
        m_q = np.rint(np.where(meas_ok[:, None], meas, 0) * 4).astype(int).tolist()
        for m in range(pred.shape[0]):
            hw = int(ft.window_half[m])
            if hw > 0 and pred_ok[m]:
                p = p_int[m]
                cv2.rectangle(out, (p[0] - hw, p[1] - hw), (p[0] + hw, p[1] + hw), (70, 110, 255), 1)
            if meas_ok[m]:
                c = (40, 200, 70) if ft.source[m] == 1 else (230, 200, 20)
                cv2.circle(out, tuple(m_q[m]), 4 * 6, c, 1, shift=2)
                if not self.playing:             # the ids when paused or scrubbing (text is the slow part)
                    cv2.putText(out, str(m), tuple(np.rint(meas[m] + [6, -6]).astype(int)), cv2.FONT_HERSHEY_PLAIN,
                                0.7, (255, 255, 0), 1)
            elif ft.rejected[m] and pred_ok[m]:
                cv2.drawMarker(out, tuple(p_int[m]), (230, 30, 30), cv2.MARKER_TILTED_CROSS, 8, 1)
        return out

    def _images(self, k: int):
        """Frame ``k``'s images, decoded ahead when playing; the next frames are queued."""
        fut = self._decoded.pop(k, None)
        pair = fut.result() if fut is not None else self.s.recording.gray(k)
        if self.playing:
            for j in range(k + 1, min(k + 1 + 3 * IMAGE_EVERY, self.s.n_frames)):
                if j % IMAGE_EVERY == 0 and j not in self._decoded:
                    self._decoded[j] = self._decoder.submit(self.s.recording.gray, j)
        for j in [j for j in self._decoded if j < k or j > k + 8]:
            self._decoded.pop(j)
        return pair

    def render_frame(self, k: int) -> None:
        """Compute and send everything of frame ``k`` (no locking; see :meth:`show`)."""
        s = self.s
        v = s.frame_view(k, color_by=self._color_by, estimate=self._estimate)
        cmap, lo, hi, _ = self.color_scale()
        mesh_map = cmap if self._color_by != "error" else _DIVERGING
        mlo, mhi = (lo, hi) if self._color_by != "error" else (-self._scale_mm, self._scale_mm)
        idx = np.clip(((v.mesh_values - mlo) / (mhi - mlo) * 255).astype(int), 0, 255)
        vertex_rgba = np.column_stack([mesh_map[idx], np.full(idx.size, 255, np.uint8)])
        g = float(self.g_exaggerate.value) if hasattr(self, "g_exaggerate") else 1.0
        c, nrm = s.frame.center_mm, s.frame.normal

        def ex(p):
            """Points with their deflection (distance from the rim plane) scaled by g (display only)."""
            p = np.asarray(p, float)
            return p if g == 1.0 else p + (g - 1.0) * ((p - c) @ nrm)[..., None] * nrm

        verts = (ex(v.mesh_vertices) * _M).astype(np.float32)
        # the camera images: every frame when scrubbing, every IMAGE_EVERY-th in playback (their overlay
        # and four JPEG encodings are most of a frame's work; the membrane and markers move every frame)
        draw_images = (s.has_images and (self.scene_images or not self.headless)
                       and (not self.playing or k % IMAGE_EVERY == 0))
        if draw_images:
            left, right = self._images(k)
            ov_l, ov_r = self._overlay(left, 0, k), self._overlay(right, 1, k)
        measured_ok = np.all(np.isfinite(v.measured), axis=1)
        held = ~v.is_measurement
        ref = v.truth if v.truth is not None else v.measured
        lift = s.frame.normal * 1.0  # draw markers 1 mm above the surface (display only: no depth fight)
        mesh = trimesh.Trimesh(verts, v.mesh_faces, vertex_colors=vertex_rgba, process=False)
        with self.server.atomic():
            # smooth colours: one mesh with a colour per vertex (interpolated across faces), re-sent
            self.membrane = self.server.scene.add_mesh_trimesh("/membrane", mesh)
            self.membrane.on_click(_reported(self, self._on_membrane_click))
            self.mesh_vertices = verts
            self.pc["measured"].points = ((ex(v.measured[measured_ok & v.is_measurement]) + lift) * _M).astype(np.float32)
            self.pc["predicted"].points = ((ex(v.predicted) + lift) * _M).astype(np.float32)
            ho = held & np.all(np.isfinite(ref), axis=1)
            self.pc["held_out"].points = ((ex(ref[ho]) + lift) * _M).astype(np.float32)
            if self._color_by == "error":       # each held-out marker in the colour of its prediction's error
                err = np.abs((v.predicted[ho] - ref[ho]) @ s.frame.normal)
                self.pc["held_out"].colors = cmap[np.clip((err - lo) / (hi - lo) * 255, 0, 255).astype(int)]
            else:
                self.pc["held_out"].colors = np.array([(245, 140, 20)], np.uint8)
            missing = ~measured_ok & v.is_measurement & ~v.rejected
            _set_points(self.pc["missing"], ((ex(v.predicted[missing]) + lift) * _M).astype(np.float32))
            _set_points(self.pc["rejected"], ((ex(v.predicted[v.rejected]) + lift) * _M).astype(np.float32))
            if self.b_model is not None:
                b_pred = s.frame.to_world(s.xy, self.b_model.run.prior_mm[k])
                self.pc["b_predicted"].points = ((ex(b_pred) + lift) * _M).astype(np.float32)
            else:
                _set_points(self.pc["b_predicted"], np.zeros((0, 3), np.float32))
            if ho.any():
                self.err_lines.points = (np.stack([ex(ref[ho]), ex(v.predicted[ho])], axis=1) * _M).astype(np.float32)
            if self.selected_point is not None:
                sp = s.frame.to_world(self.selected_point, float(s.point_series(self.selected_point).mean[k]))
                self.selected_pc.points = (ex(sp[None]) * _M).astype(np.float32)
            else:
                self.selected_pc.points = (ex(v.predicted[self.selected_marker][None]) * _M).astype(np.float32)
            self.tl_cursor.points = self._cursor_points(k)
            if draw_images and self.scene_images and (not self.playing or k % FRUSTUM_EVERY == 0):
                self.frusta[0].image = ov_l
                self.frusta[1].image = ov_r
            if draw_images and not self.headless:
                self.g_left.image = ov_l
                self.g_right.image = ov_r
            locked = getattr(s.current.run, "locked", None)
            lock_word = ("" if locked is None else "; **locked**" if locked[k] else
                         "; **not locked** (frequencies being found or oscillators learnt: predictions a quarter "
                         "period or more ahead are the motion one period before)")
            self.g_time.content = (f"frame **{k}** of {s.n_frames - 1}, t = {v.t:.3f} s, "
                                   f"{int(measured_ok.sum())} of {len(measured_ok)} markers measured{lock_word}")
            self._suppress = True
            try:
                self.g_frame.value = k
            finally:
                self._suppress = False

    def show(self, k: int) -> None:
        """Draw frame ``k`` (clamped); serialised, so tabs and playback cannot interleave, and
        latest-wins: a request overtaken by a newer one while it waited is not drawn (a flood of
        scrubbing costs one frame, not a queue of them)."""
        k = int(np.clip(k, 0, self.s.n_frames - 1))
        with self._seq_lock:
            self._seq += 1
            mine = self._seq
        with self._lock:
            if mine != self._seq:
                return                         # a newer request is waiting: it draws
            self.frame = k
            self.render_frame(k)
            # the plot's "now" marker follows: at once when scrubbing, 4 times a second in playback
            now = time.perf_counter()
            if hasattr(self, "g_plot") and (not self.playing or now - self._plot_t > 0.25):
                self._plot_t = now
                self.g_plot.data = self._plot_data()


def serve(recording=None, *, host: str = "127.0.0.1", port: int = 8080, model: ModelParams | None = None,
          selection: Selection = Selection(), log=print, block: bool = True, export_root=None, save_dir=None):
    """Start the app on ``recording`` (a recording directory or a tracks file; default: the sample
    recording); returns ``(server, app)`` when ``block`` is False. ``save_dir``: where the panel's
    "Save model" writes ``fitted.json`` (none: saving is off)."""
    from .sample import ensure_sample_recording

    path = Path(recording) if recording is not None else ensure_sample_recording()
    # The app's matrix products are small (per-frame mesh and marker updates): BLAS threads
    # only slow them on these 2-core machines, so the whole app process uses one.
    from threadpoolctl import threadpool_limits

    threadpool_limits(1, user_api="blas")
    session = Session(path, model, selection, log=log)
    server = viser.ViserServer(host=host, port=port, verbose=False)
    if port and server.get_port() != port:       # viser moves to the next free port: say so
        log(f"membrane app: port {port} was taken; serving at port {server.get_port()} instead")
    guard_gui_messages(server)
    quiet_malformed_frames()
    app = MembraneApp(server, session, save_dir=save_dir)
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


def _y_range(data, bands=()) -> tuple[float, float]:
    """The y range of a plot's series (data[1:]) from their finite values, padded by 5 %: each
    series' 0.5-99.5 % range, so that the filter's start does not flatten the rest of the plot.
    The series at indices ``bands`` (a +-2 sigma envelope) are left out when others have data: an
    acquisition's or a restart's prior band of tens of mm for a second would otherwise squash a
    real heart's few millimetres into a line (seen on the heart phantom)."""
    ys = [np.asarray(d, dtype=np.float64) for i, d in enumerate(data) if i and i not in bands]
    finite = [f for f in (y[np.isfinite(y)] for y in ys) if f.size]
    if not finite and bands:
        return _y_range(data)
    if not finite:
        return -1.0, 1.0
    lo = min(float(np.percentile(f, 0.5)) for f in finite)
    hi = max(float(np.percentile(f, 99.5)) for f in finite)
    pad = 0.05 * (hi - lo) if hi > lo else max(abs(hi), 1.0) * 0.05
    return lo - pad, hi + pad


def _scales(data, bands=()) -> dict:
    """x in seconds; y fixed to the range of the data that exist (see :func:`_y_range`)."""
    return {"x": uplot.Scale(time=False), "y": uplot.Scale(auto=False, range=_y_range(data, bands))}


def _set_plot(handle, data, bands=()) -> None:
    """New data for a plot, and its y range when that moved (a new message only then)."""
    rng = _y_range(data, bands)
    old = handle.scales["y"].get("range") if handle.scales and "y" in handle.scales else None
    if old is None or not np.allclose(old, rng, rtol=1e-6, atol=1e-9):
        handle.scales = _scales(data, bands)
    handle.data = data


#: Exports of a recording the app keeps in its export folder (older ones are removed).
MAX_EXPORTS = 5


def _prune_exports(root: Path, name: str, *, keep: int) -> int:
    """Remove all but the ``keep`` newest export folders of recording ``name`` under ``root``
    (only folders the app made: ``NAME-YYYYmmdd-HHMMSS[-n]`` holding an ``index.html``)."""
    import re
    import shutil

    pattern = re.compile(re.escape(name) + r"-\d{8}-\d{6}(-\d+)?$")
    mine = sorted((p for p in root.glob(f"{name}-*") if p.is_dir() and pattern.match(p.name)
                   and (p / "index.html").is_file()), key=lambda p: p.stat().st_mtime)
    old = mine[:-keep] if keep > 0 else mine
    for p in old:
        shutil.rmtree(p, ignore_errors=True)
    return len(old)
