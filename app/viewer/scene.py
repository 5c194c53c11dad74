"""The app's 3-D scene: the membrane, markers, rim, cameras and their images, drawn frame by
frame into handles created once (:class:`SceneMixin`, a part of :class:`app.viewer.MembraneApp`)."""

from __future__ import annotations

import math
import time

import cv2
import numpy as np

from .drawing import (
    DIVERGING,
    FRUSTUM_EVERY,
    IMAGE_EVERY,
    M_PER_MM,
    SEQUENTIAL,
    TIMELINE_H_MM,
    colorbar,
    glb_mesh,
    rot_to_wxyz,
    set_points,
)
from .patches import reported


class SceneMixin:
    """The 3-D scene of :class:`app.viewer.MembraneApp`: built once, drawn per frame."""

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
        self._held_out_coloured = True         # the held-out markers' colours are per marker (re-sent once when not)
        ang = np.linspace(0, 2 * np.pi, 121)
        rim = fr.to_world(np.column_stack([fr.radius_mm * np.cos(ang), fr.radius_mm * np.sin(ang)]))
        sc.add_line_segments("/rim", np.stack([rim[:-1], rim[1:]], axis=1) * M_PER_MM, colors=(30, 30, 30),
                             thickness=2.0, thickness_units="screen")
        sc.add_frame("/membrane_frame", wxyz=rot_to_wxyz(fr.rotation().T), position=tuple(fr.center_mm * M_PER_MM),
                     axes_length=0.02, axes_radius=0.0008)
        empty = np.zeros((0, 3), np.float32)
        # float32 (viser's default is float16: 0.24 mm steps at 0.3 m from the camera, more than the
        # errors the markers show)
        self.pc = {name: sc.add_point_cloud(f"/markers/{name}", empty, colors=col, point_size=0.0025,
                                            point_shape="circle", precision="float32")
                   for name, col in (("measured", (30, 170, 60)), ("predicted", (40, 90, 230)),
                                     ("held_out", (245, 140, 20)), ("missing", (150, 150, 150)),
                                     ("rejected", (220, 30, 30)), ("b_predicted", (150, 40, 200)))}
        # the points of interest (a tool's targets): their predictions, as diamonds (rows first in the timeline)
        self.poi_pc = sc.add_point_cloud("/markers/points_of_interest", empty, colors=(0, 190, 220), point_size=0.004,
                                         point_shape="diamond", precision="float32")
        self.err_lines = sc.add_line_segments("/markers/errors", np.zeros((1, 2, 3), np.float32), colors=(245, 140, 20),
                                              thickness=2.0, thickness_units="screen")
        self.selected_pc = sc.add_point_cloud("/selected", empty, colors=(250, 0, 200), point_size=0.004,
                                              point_shape="diamond", precision="float32")
        # the occlusion timeline: markers (rows, 0 at the top) x frames (columns), below the membrane in
        # its plane; a click on it jumps to that frame and marker
        a = fr.radius_mm
        self._tl_center = np.array([0.0, -(a + 8.0 + 0.5 * TIMELINE_H_MM)])          # membrane (x, y), mm
        self._tl_size = (2 * a, TIMELINE_H_MM)
        self.timeline = sc.add_image("/timeline", self._timeline_image(), render_width=self._tl_size[0] * M_PER_MM,
                                     render_height=self._tl_size[1] * M_PER_MM, format="png",
                                     wxyz=rot_to_wxyz(fr.rotation().T), position=tuple(fr.to_world(self._tl_center) * M_PER_MM))
        self.timeline.on_click(reported(self, self._on_timeline_click))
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
                                                     wxyz=rot_to_wxyz(R.T), position=tuple(c * M_PER_MM),
                                                     color=(60, 60, 60)))

    def membrane_view_pose(self):
        """A camera pose ``(position, look_at, up)`` (world, m) that frames the membrane and the
        timeline below it: on the cameras' side of the membrane, 20 degrees off its normal, far
        enough that both fill about two thirds of a 50-degree view."""
        fr = self.s.frame
        a = fr.radius_mm
        target = fr.to_world(np.array([0.0, -0.5 * (8.0 + TIMELINE_H_MM)]))
        R = fr.rotation()
        n = R[2] if R[2] @ (np.zeros(3) - fr.center_mm) > 0 else -R[2]     # towards the stereo pair
        dist = 1.5 * (a + 0.5 * (8.0 + TIMELINE_H_MM)) / math.tan(math.radians(25.0))
        view = math.cos(math.radians(20.0)) * n - math.sin(math.radians(20.0)) * R[1]
        return tuple((target + dist * view) * M_PER_MM), tuple(target * M_PER_MM), (0.0, -1.0, 0.0)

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
            pos, look, up = (0.0, 0.0, 0.0), tuple(fr.center_mm * M_PER_MM), (0.0, -1.0, 0.0)
            # a tracks file has no calibration: the world origin (its left camera), a 50-degree view
            fov = (float(2 * np.arctan(0.5 * cal.image_size[1] / cal.K1[1, 1])) if cal is not None
                   else math.radians(50.0))
        else:
            R = fr.rotation()
            n = R[2] if R[2] @ (np.zeros(3) - fr.center_mm) > 0 else -R[2]
            c = fr.to_world(self._tl_center)
            pos, look, up = tuple((c + 180.0 * n) * M_PER_MM), tuple(c * M_PER_MM), tuple(R[1] * (1 if n @ R[2] > 0 else -1))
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
            return DIVERGING, -self._scale_mm, self._scale_mm, "deflection along the normal [mm]"
        run = self.s.current.run
        late = self.s.t > self.s.t[0] + min(1.0, 0.3 * (self.s.t[-1] - self.s.t[0]))
        if self._color_by == "std":
            hi = float(np.nanpercentile(run.prior_std_mm[late], 99)) if late.any() else 1.0
            return SEQUENTIAL, 0.0, max(hi, 1e-3), "standard deviation of the deflection [mm]"
        ref = self.s.truth_deflection if self.s.truth_deflection is not None else self.s.measured
        held = ~self.s.current.is_measurement
        e = np.abs(run.prior_mm - ref)[late][:, held]
        hi = float(np.nanpercentile(e, 99)) if np.isfinite(e).any() else 1.0
        what = "truth" if self.s.truth_deflection is not None else "measurement"
        return SEQUENTIAL, 0.0, max(hi, 0.05), f"held-out markers: |prediction - {what}| [mm]"

    def _update_colorbar(self) -> None:
        if hasattr(self, "g_colorbar"):
            cmap, lo, hi, label = self.color_scale()
            self.g_colorbar.image = colorbar(cmap, lo, hi, label)

    def _on_membrane_click(self, event) -> None:
        xy = self.s.membrane_point(np.asarray(event.ray_origin) / M_PER_MM, event.ray_direction)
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

    def _draw_membrane_in_place(self, verts, faces, vertex_rgba) -> None:
        """The membrane of an export (a recorded playback): a surface whose vertices are updated in
        place and the deflection's colours as points on it. A re-sent coloured mesh is removed by
        viser's client while its replacement is parsed, so a playback showed no membrane in about a
        quarter of its moments; updated properties are drawn at once."""
        sc = self.server.scene
        if self.membrane is None:
            self.membrane = sc.add_mesh_simple("/membrane", verts, faces, color=(190, 190, 196), side="double",
                                               flat_shading=False)
            self._membrane_colors = sc.add_point_cloud("/membrane_colours", verts, colors=vertex_rgba[:, :3],
                                                       point_size=0.0035, point_shape="circle", precision="float32")
        else:
            self.membrane.vertices = verts
            self._membrane_colors.points = verts
            self._membrane_colors.colors = vertex_rgba[:, :3]

    def render_frame(self, k: int) -> None:
        """Compute and send everything of frame ``k`` (no locking; see :meth:`show`)."""
        s = self.s
        v = s.frame_view(k, color_by=self._color_by, estimate=self._estimate)
        cmap, lo, hi, _ = self.color_scale()
        mesh_map = cmap if self._color_by != "error" else DIVERGING
        mlo, mhi = (lo, hi) if self._color_by != "error" else (-self._scale_mm, self._scale_mm)
        idx = np.clip(((v.mesh_values - mlo) / (mhi - mlo) * 255).astype(int), 0, 255)
        vertex_rgba = np.column_stack([mesh_map[idx], np.full(idx.size, 255, np.uint8)])
        g = float(self.g_exaggerate.value) if hasattr(self, "g_exaggerate") else 1.0
        c, nrm = s.frame.center_mm, s.frame.normal

        def ex(p):
            """Points with their deflection (distance from the rim plane) scaled by g (display only)."""
            p = np.asarray(p, float)
            return p if g == 1.0 else p + (g - 1.0) * ((p - c) @ nrm)[..., None] * nrm

        verts = (ex(v.mesh_vertices) * M_PER_MM).astype(np.float32)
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
        with self.server.atomic():
            if self.headless:
                self._draw_membrane_in_place(verts, v.mesh_faces, vertex_rgba)
            else:
                # smooth colours: one mesh with a colour per vertex (interpolated across faces), its
                # GLB re-sent as a property of the one node (a new node each frame cost 0.7 ms more)
                glb = glb_mesh(verts, v.mesh_faces, vertex_rgba)
                if self.membrane is None:
                    self.membrane = self.server.scene.add_glb("/membrane", glb)
                    self.membrane.on_click(reported(self, self._on_membrane_click))
                else:
                    self.membrane.glb_data = glb
            self.mesh_vertices = verts
            self.pc["measured"].points = ((ex(v.measured[measured_ok & v.is_measurement]) + lift) * M_PER_MM).astype(np.float32)
            self.pc["predicted"].points = ((ex(v.predicted) + lift) * M_PER_MM).astype(np.float32)
            ho = held & np.all(np.isfinite(ref), axis=1)
            self.pc["held_out"].points = ((ex(ref[ho]) + lift) * M_PER_MM).astype(np.float32)
            if self._color_by == "error":       # each held-out marker in the colour of its prediction's error
                err = np.abs((v.predicted[ho] - ref[ho]) @ s.frame.normal)
                self.pc["held_out"].colors = cmap[np.clip((err - lo) / (hi - lo) * 255, 0, 255).astype(int)]
            elif self._held_out_coloured:      # back to one colour: sent once, not per frame
                self.pc["held_out"].colors = np.array([(245, 140, 20)], np.uint8)
            self._held_out_coloured = self._color_by == "error"
            poi = s.poi if s.poi is not None and s.poi.size == v.predicted.shape[0] else None
            if poi is not None and poi.any():
                self.poi_pc.points = ((ex(v.predicted[poi]) + 2 * lift) * M_PER_MM).astype(np.float32)
            missing = ~measured_ok & v.is_measurement & ~v.rejected
            set_points(self.pc["missing"], ((ex(v.predicted[missing]) + lift) * M_PER_MM).astype(np.float32))
            set_points(self.pc["rejected"], ((ex(v.predicted[v.rejected]) + lift) * M_PER_MM).astype(np.float32))
            if self.b_model is not None:
                b_pos = self._b_positions()
                b_pred = b_pos[k] if b_pos is not None else s.frame.to_world(s.xy, self.b_model.run.prior_mm[k])
                self.pc["b_predicted"].points = ((ex(b_pred) + lift) * M_PER_MM).astype(np.float32)
            else:
                set_points(self.pc["b_predicted"], np.zeros((0, 3), np.float32))
            if ho.any():
                self.err_lines.points = (np.stack([ex(ref[ho]), ex(v.predicted[ho])], axis=1) * M_PER_MM).astype(np.float32)
            if self.selected_point is not None:
                sp = s.frame.to_world(self.selected_point, float(s.point_series(self.selected_point).mean[k]))
                self.selected_pc.points = (ex(sp[None]) * M_PER_MM).astype(np.float32)
            else:
                self.selected_pc.points = (ex(v.predicted[self.selected_marker][None]) * M_PER_MM).astype(np.float32)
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
            if hasattr(self, "g_deflection_plot") and (not self.playing or now - self._plot_t > 0.25):
                self._plot_t = now
                self.g_deflection_plot.data = self._plot_data()
