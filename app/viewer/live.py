"""``membrane app --live ADDR``: the app following a live run (``membrane live``) as it goes.

It subscribes to the run's stream (:mod:`app.live.stream`) in a thread and draws, at most
``fps`` times a second, the newest frame: each point's predicted 3-D positions at the horizons
(the nearest horizon larger; the scene in metres, as the app's), its status (frame, time, locked,
a decision pending, the frames dropped, the latency from capture to publish and to the app), a
latency plot over the last ``window_s`` seconds and one point's predicted deflection over them.
With ``--control ADDR`` (the run's ``membrane live --control``), the model's sliders and "Apply"
ask the run to change its model: the run re-filters its kept frames with it beside its frame path
and takes it at a frame boundary (:meth:`estimator.run.live.LiveFilter.rebuild`); the stream's
notices say when.
"""

from __future__ import annotations

import collections
import threading
import time

import numpy as np
import viser
import viser.uplot as uplot

from ..live.stream import MODEL_KEYS, send_control, subscribe
from .drawing import M_PER_MM
from .plots import set_plot

__all__ = ["LiveView", "serve_live"]

COLOURS = ((230, 40, 40), (240, 150, 30), (40, 90, 230), (40, 170, 60), (150, 40, 200))


class LiveView:
    """The live view on ``server`` of the stream at ``address`` (see the module docstring)."""

    def __init__(self, server: viser.ViserServer, address: str, *, control: str | None = None,
                 window_s: float = 10.0, fps: float = 15.0, log=print):
        self.server, self.address, self.control, self.log = server, address, control, log
        self.window_s, self.period = float(window_s), 1.0 / float(fps)
        self._lock = threading.Lock()
        self.latest: dict | None = None
        self.ended: dict | None = None
        self.notices: collections.deque = collections.deque(maxlen=5)
        self.received = 0
        self._series: collections.deque = collections.deque()   # (t_s, publish ms, receipt ms, deflection)
        self._drawn = -1
        self.drawn: dict | None = None            # the message drawn last
        self.drawing = True                       # False: the view keeps listening, draws nothing
        self._framed = False
        self._stop = threading.Event()
        self.point = 0
        self._build()
        self._threads = [threading.Thread(target=self._listen, name="membrane-live-sub", daemon=True),
                         threading.Thread(target=self._draw_loop, name="membrane-live-draw", daemon=True)]
        for th in self._threads:
            th.start()

    # ------------------------------------------------------------------ gui
    def _build(self) -> None:
        gui, sc = self.server.gui, self.server.scene
        self.clouds = []
        self.g_status = gui.add_markdown(f"waiting for `{self.address}` ...")
        self.g_point = gui.add_number("Point (its deflection below)", initial_value=0, min=0, step=1)
        self.g_point.on_update(lambda _: self._on_point())
        self.g_latency = gui.add_uplot((np.zeros(1),) * 3, (
            uplot.Series(label="t [s]"), uplot.Series(label="capture to publish [ms]", stroke="blue", width=1),
            uplot.Series(label="capture to this app [ms]", stroke="gray", width=1)), title="latency [ms]", aspect=2.2)
        self.g_deflection = gui.add_uplot((np.zeros(1),) * 2, (
            uplot.Series(label="t [s]"), uplot.Series(label="predicted, first horizon", stroke="red", width=1)),
            title="deflection [mm]", aspect=2.2)
        self.sliders = {}
        if self.control is not None:
            with gui.add_folder("Model (asks the live run)"):
                for k in MODEL_KEYS:
                    self.sliders[k] = gui.add_number(k, initial_value=0.0, min=0.0, step=1e-4)
                self.g_apply = gui.add_button("Apply")
                self.g_apply.on_click(lambda _: self.apply())
        self._sc = sc

    def _on_point(self) -> None:
        try:
            p = int(self.g_point.value)
        except (TypeError, ValueError):
            return
        with self._lock:
            self.point = max(0, p)
            self._series.clear()

    def apply(self) -> dict:
        """Ask the run for the sliders' model (the values that differ from the stream's); returns them."""
        with self._lock:
            msg = self.latest
        if msg is None or self.control is None:
            return {}
        changes = {k: float(h.value) for k, h in self.sliders.items()
                   if np.isfinite(float(h.value)) and float(h.value) != msg["model"].get(k)}
        if changes:
            try:
                send_control(self.control, changes)
            except TimeoutError as e:
                self.notices.append(str(e))
        return changes

    # ----------------------------------------------------------- the stream
    def _listen(self) -> None:
        while not self._stop.is_set():
            try:
                for m in subscribe(self.address, timeout_s=1.0, until_end=False):
                    self._take(m)
                    if self._stop.is_set():
                        return
            except TimeoutError:
                continue
            except Exception as e:          # a malformed message: said, and the view goes on
                self.notices.append(f"stream: {type(e).__name__}: {e}")
                time.sleep(0.2)

    def _take(self, m: dict) -> None:
        kind = m.get("kind")
        with self._lock:
            if kind == "notice":
                self.notices.append(str(m.get("text")))
                return
            if kind == "end":
                self.ended = m
                return
            if kind != "frame":
                return
            self.latest, self.received = m, self.received + 1
            self.ended = None
            p = min(self.point, len(m["points"]) - 1)
            d = m["deflection_mm"][0][p] if m["deflection_mm"] else None
            self._series.append((m["t_s"], 1e3 * (m["t_publish_s"] - m["t_capture_s"]),
                                 1e3 * (m["t_receive_s"] - m["t_capture_s"]), np.nan if d is None else d))
            while self._series and self._series[0][0] < m["t_s"] - self.window_s:
                self._series.popleft()

    # -------------------------------------------------------------- drawing
    def _draw_loop(self) -> None:
        while not self._stop.wait(self.period):
            if not self.drawing:
                continue
            try:
                self.draw()
            except Exception as e:                  # never the end of the view: said in its status
                self.notices.append(f"drawing: {type(e).__name__}: {e}")

    def draw(self) -> bool:
        """Draw the newest frame if it is new; True where it drew."""
        with self._lock:
            m, series, ended, notices = self.latest, list(self._series), self.ended, list(self.notices)
            n = self.received
        if m is None or (n == self._drawn and ended is None):
            return False
        self._drawn, self.drawn = n, m
        pos = np.asarray(m["position_mm"], np.float64)            # (H, P, 3)
        if not self._framed:
            self._framed = self._frame_camera(pos[0])
        with self.server.atomic():
            for h in range(pos.shape[0]):
                pts = (np.nan_to_num(pos[h]) * M_PER_MM).astype(np.float32)
                if h >= len(self.clouds):
                    self.clouds.append(self._sc.add_point_cloud(
                        f"/live/horizon_{h}", pts, colors=COLOURS[h % len(COLOURS)], point_size=0.003,
                        point_shape="circle", precision="float32"))
                else:
                    self.clouds[h].points = pts
            lat = np.array([s[1] for s in series])
            self.g_status.content = self._status(m, lat, ended, notices)
            if series:
                t = np.array([s[0] for s in series])
                data = (t, lat, np.array([s[2] for s in series]))
                set_plot(self.g_latency, data)
                set_plot(self.g_deflection, (t, np.array([s[3] for s in series], float)))
            if self.sliders and not getattr(self, "_sliders_set", False):
                for k, h in self.sliders.items():
                    h.value = float(m["model"][k])
                self._sliders_set = True
        return True

    def _frame_camera(self, pts_mm: np.ndarray) -> bool:
        """The first view framed on the points: from the cameras' side of their plane (the world's
        origin is the left camera), 20 degrees off its normal, far enough to show them all."""
        p = pts_mm[np.isfinite(pts_mm).all(axis=1)]
        if p.shape[0] < 3:
            return False
        c = p.mean(axis=0)
        n = np.linalg.svd(p - c)[2][2]
        n = n if n @ (np.zeros(3) - c) > 0 else -n
        side = np.cross(n, [1.0, 0.0, 0.0])
        side = side / (np.linalg.norm(side) or 1.0)
        r = float(np.max(np.linalg.norm(p - c, axis=1))) + 5.0
        view = np.cos(np.radians(20.0)) * n + np.sin(np.radians(20.0)) * side
        pos, look = tuple((c + 1.6 * r / np.tan(np.radians(25.0)) * view) * M_PER_MM), tuple(c * M_PER_MM)
        self.server.scene.set_up_direction("-y")
        self.server.initial_camera.position, self.server.initial_camera.look_at = pos, look
        self.server.initial_camera.up = (0.0, -1.0, 0.0)
        for client in self.server.get_clients().values():
            client.camera.position, client.camera.look_at = pos, look
        return True

    def _status(self, m: dict, lat: np.ndarray, ended, notices) -> str:
        horizons = ", ".join(f"{h:g}" for h in m["horizons_s"])
        lines = [f"**frame {m['frame']}** (t = {m['t_s']:.2f} s) · "
                 + ("locked" if m["locked"] else "**not locked**: do not follow")
                 + (" · a decision pending" if m["pending"] else ""),
                 f"dropped **{m['dropped']}** · {len(m['points'])} points at {horizons} s ahead "
                 f"(colours: {', '.join('red orange blue green purple'.split()[:len(m['horizons_s'])])})"]
        if lat.size:
            lines.append(f"latency capture to publish, last {self.window_s:g} s: p50 {np.percentile(lat, 50):.1f} ms, "
                         f"p99 {np.percentile(lat, 99):.1f} ms, largest {lat.max():.1f} ms")
        if ended is not None:
            lines.append(f"**the run ended**: {ended.get('reason')} ({ended.get('frames')} frames, "
                         f"{ended.get('dropped')} dropped)")
        lines += [f"- {n}" for n in notices]
        return "\n\n".join(lines)

    def close(self) -> None:
        self._stop.set()


def serve_live(address: str, *, control: str | None = None, host: str = "127.0.0.1", port: int = 8080,
               log=print, block: bool = True):
    """Serve the live view of the stream at ``address``; returns ``(server, view)`` when not ``block``."""
    server = viser.ViserServer(host=host, port=port, verbose=False)
    view = LiveView(server, address, control=control, log=log)
    log(f"membrane app: following the live run at {address} on http://{host}:{server.get_port()}")
    if not block:
        return server, view
    try:
        server.sleep_forever()
    except KeyboardInterrupt:
        view.close()
        server.stop()
    return server, view
