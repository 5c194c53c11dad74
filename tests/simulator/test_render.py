"""The simulator's images against OpenCV's projection and its own visibility flags."""

import numpy as np

from simulator import RENDER_SUPERSAMPLING, build_scene, run_physics
from simulator.render import MembraneScene
from vision.recording import Recording


def test_marker_centres_agree_with_projectPoints(short_recording):
    """The dark-weighted centroid of each rendered marker (clean surroundings) against
    cv2.projectPoints of the true 3-D centre, distortion included."""
    rec = Recording(short_recording)
    tr, cal = rec.truth, rec.calibration
    errs = []
    yy, xx = np.mgrid[0:19, 0:19]
    for k in range(0, 108, 6):
        for side, img, vis in zip(("left", "right"), rec.gray(k), (tr.visible_left[k], tr.visible_right[k])):
            uv = cal.project(tr.position_mm[k], side)
            for m in np.flatnonzero(vis):
                x0, y0 = int(round(uv[m, 0])) - 9, int(round(uv[m, 1])) - 9
                win = img[y0:y0 + 19, x0:x0 + 19].astype(float)
                if win.shape != (19, 19):
                    continue
                border = np.concatenate([win[0], win[-1], win[:, 0], win[:, -1]])
                bg = np.median(border)
                if border.min() < bg - 25:  # a rod, the rim or a highlight in the window
                    continue
                w = np.clip(bg - win, 0, None)
                w[w < 0.2 * w.max()] = 0
                errs.append(np.hypot((w * xx).sum() / w.sum() + x0 - uv[m, 0], (w * yy).sum() / w.sum() + y0 - uv[m, 1]))
    errs = np.array(errs)
    assert errs.size > 300
    assert np.median(errs) < 0.08 and errs.max() < 0.25  # px


def test_visibility_flags_agree_with_the_rendered_images(short_recording):
    """Rendering with and without the instruments: a marker flagged visible has no rod pixel
    over its footprint, a marker flagged hidden (and in view) has some."""
    rec = Recording(short_recording)
    tr, cal = rec.truth, rec.calibration
    scene = build_scene("paper", 3)
    fields, _ = run_physics(scene, tr.t, progress=False)
    p = scene.preset
    g = scene.grid[0] + scene.grid[1] * np.arange(scene.grid[2])
    X, Y = np.meshgrid(g, g)
    I_grid = scene.mesh.interpolation(np.column_stack([X.ravel(), Y.ravel()]))
    views = [MembraneScene(cam, scene.frame.center_mm, scene.frame.rotation(), p.radius_mm, scene.marker_xy, 2.5,
                           scene.grid, ss=RENDER_SUPERSAMPLING) for cam in scene.cameras]
    checked_hidden = checked_visible = 0
    n = scene.grid[2]
    for k in (5, 30, 55, 100):
        u = (I_grid @ fields[k]).reshape(n, n).astype(np.float32)
        uy, ux = np.gradient(u, scene.grid[1])
        for side, view, vis in zip(("left", "right"), views, (tr.visible_left[k], tr.visible_right[k])):
            with_rods = view.render(u, ux, uy, scene.rods_world(float(tr.t[k])))
            without = view.render(u, ux, uy, ())
            rod_px = np.abs(with_rods - without) > 1e-6
            uv = cal.project(tr.position_mm[k], side)
            H, W = rod_px.shape
            sy, sx = np.mgrid[0:H, 0:W]
            sub_u, sub_v = (sx + 0.5) / RENDER_SUPERSAMPLING - 0.5, (sy + 0.5) / RENDER_SUPERSAMPLING - 0.5
            for m in range(40):
                foot = (sub_u - uv[m, 0]) ** 2 + (sub_v - uv[m, 1]) ** 2 < (2.5 / 0.44) ** 2
                in_view = 2 < uv[m, 0] < W / RENDER_SUPERSAMPLING - 3 and 2 < uv[m, 1] < H / RENDER_SUPERSAMPLING - 3
                if vis[m]:
                    assert not rod_px[foot].any(), (k, side, m)
                    checked_visible += 1
                elif in_view:
                    assert rod_px[foot].any(), (k, side, m)
                    checked_hidden += 1
    assert checked_hidden > 20 and checked_visible > 100
