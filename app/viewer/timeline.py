"""The occlusion timeline (markers x frames, below the membrane) and playback
(:class:`TimelineMixin`, a part of :class:`app.viewer.MembraneApp`)."""

from __future__ import annotations

import threading
import time

import numpy as np

from ..session import OCCLUSION_CODES
from .drawing import M_PER_MM, OCCLUSION_RGB, TIMELINE_ROW_PX


class TimelineMixin:
    """The occlusion timeline and playback of :class:`app.viewer.MembraneApp`."""

    def _timeline_image(self) -> np.ndarray:
        """The occlusion timeline as an RGB image: one column per frame, ``TIMELINE_ROW_PX`` rows
        per marker (marker 0 at the top)."""
        code = self.s.occlusion_states()                     # (F, M)
        img = OCCLUSION_RGB[code.T]                          # (M, F, 3)
        return np.ascontiguousarray(np.repeat(img, TIMELINE_ROW_PX, axis=0))

    def _cursor_points(self, k: int) -> np.ndarray:
        """The current frame's vertical line across the timeline (world, m), lifted off it."""
        fr, F = self.s.frame, self.s.n_frames
        x = self._tl_center[0] + self._tl_size[0] * ((k + 0.5) / F - 0.5)
        y0, y1 = self._tl_center[1] - 0.5 * self._tl_size[1], self._tl_center[1] + 0.5 * self._tl_size[1]
        ends = fr.to_world(np.array([[x, y0], [x, y1]]), 0.3)
        return (ends[None] * M_PER_MM).astype(np.float32)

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
        o = np.asarray(event.ray_origin, float) / M_PER_MM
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
        marker = self.selected_marker if bool(self.g_occlusion_marker.value) else None
        k = self.s.next_occlusion(self.frame, direction, marker=marker)
        if k is None:
            self.g_occlusion_status.content = "no further occlusion " + ("after" if direction > 0 else "before") + \
                f" frame {self.frame}" + (f" for marker {marker}" if marker is not None else "")
            return
        self.g_occlusion_status.content = f"occlusion at frame {k} (t = {self.s.t[k]:.3f} s)"
        self.show(k)

    def _occlusion_md(self) -> str:
        rows = self.s.occlusion_stats()
        worst = sorted(rows, key=lambda r: r["measured"])[:8]
        lines = ["| marker | measured | occlusions | longest (s) | rejected | hidden, measured |",
                 "| ---: | ---: | ---: | ---: | ---: | ---: |"]
        lines += [f"| {r['marker']} | {100 * r['measured']:.0f} % | {r['occlusions']} | {r['longest_s']:.2f} | "
                  f"{r['rejected']} | {r['hidden_measured']} |" for r in worst]
        legend = ", ".join(f"{name}: rgb{tuple(int(c) for c in rgb)}" for name, rgb in zip(OCCLUSION_CODES, OCCLUSION_RGB))
        return ("**Occlusions** (the 8 markers measured least; the timeline below the membrane: markers "
                "top to bottom, time left to right, click it to jump)\n\n" + "\n".join(lines) + f"\n\n{legend}")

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
