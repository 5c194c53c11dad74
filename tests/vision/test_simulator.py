"""The simulator: its solver against the closed-form Bessel series, its images against OpenCV."""

import numpy as np
from scipy.special import j0, j1, jn_zeros

from vision.recording import Recording
from vision.simulator import build_scene, disk_fem_mesh
from vision.simulator.physics import MembraneFem
from vision.simulator.render import MembraneScene
from vision.simulator.simulate import _SS, run_physics

MU, D, RHO, A = 950.0, 0.1, 0.08, 60.0
OMEGA, P = 2 * np.pi * 0.653, 5.0


def bessel_series(r, t, n_terms=300):
    """Steady state of a uniformly loaded membrane under p(t) = P cos(w t), closed form."""
    c = jn_zeros(0, n_terms)
    k = c / A
    b = 2.0 / (c * j1(c))  # projection of 1 onto J0(k r) over the disk
    H = b / (MU * k**2 - RHO * OMEGA**2 + 1j * D * OMEGA)
    return np.real(P * np.exp(1j * OMEGA * t) * (j0(np.outer(r, k)) @ H))


def _fem_error(h, seconds=1.0):
    mesh = disk_fem_mesh(A, h)
    fem = MembraneFem(mesh, mu=MU, d=D, rho=RHO, shape=np.ones(len(mesh.nodes)), dt=1 / 288)
    fem.start_periodic(0.0, OMEGA, np.array([0.0, P]))
    r = np.array([0.0, 12.0, 27.0, 41.0, 54.0])
    I = mesh.interpolation(np.column_stack([r * np.cos(0.4), r * np.sin(0.4)]))
    e0 = np.abs(I @ fem.field() - bessel_series(r, 0.0)).max()
    for i in range(int(seconds * 288)):
        fem.step(P * np.cos(OMEGA * (i + 1) / 288))
    e1 = np.abs(I @ fem.field() - bessel_series(r, fem.t)).max()
    return e0, e1


def test_fem_converges_to_the_bessel_series():
    e6, _ = _fem_error(6.0, 0.0)
    e3, e3_late = _fem_error(3.0, 1.5)
    assert e6 / e3 > 3.5          # second order: halving h divides the error by ~4
    assert e3 < 0.06              # mm, on a deflection of ~6.5 mm
    assert e3_late < 1.2 * e3 + 0.01  # Newmark stepping stays on the periodic solution


def test_recording_follows_the_spec(short_recording, validate_format):
    validate_format(short_recording)
    rec = Recording(short_recording)
    assert rec.n_frames == 108 and rec.image_size == (320, 320)
    tr = rec.truth
    assert tr.position_mm.shape == (108, 40, 3)
    assert len(rec.calibration_pairs()) == 14
    scene = build_scene("paper", 3)
    left, right = scene.cameras
    np.testing.assert_allclose(rec.calibration.K1, left.K)
    np.testing.assert_allclose(rec.calibration.R, right.R)
    np.testing.assert_allclose(rec.calibration.T, right.t)
    # the truth positions are the membrane frame applied to (x, y, deflection)
    np.testing.assert_allclose(tr.position_mm, scene.frame.to_world(
        np.broadcast_to(tr.marker_xy_mm, (108, 40, 2)), tr.deflection_mm), atol=1e-9)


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
                           scene.grid, ss=_SS) for cam in scene.cameras]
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
            sub_u, sub_v = (sx + 0.5) / _SS - 0.5, (sy + 0.5) / _SS - 0.5
            for m in range(40):
                foot = (sub_u - uv[m, 0]) ** 2 + (sub_v - uv[m, 1]) ** 2 < (2.5 / 0.44) ** 2
                in_view = 2 < uv[m, 0] < W / _SS - 3 and 2 < uv[m, 1] < H / _SS - 3
                if vis[m]:
                    assert not rod_px[foot].any(), (k, side, m)
                    checked_visible += 1
                elif in_view:
                    assert rod_px[foot].any(), (k, side, m)
                    checked_hidden += 1
    assert checked_hidden > 20 and checked_visible > 100


def test_truth_deflections_agree_with_a_finer_solver(short_recording):
    rec = Recording(short_recording)
    tr = rec.truth
    fine = build_scene("paper", 3, fem_h_mm=1.0)
    fields, _ = run_physics(fine, tr.t[::12], progress=False)
    u_fine = fields @ fine.mesh.interpolation(tr.marker_xy_mm).T.toarray()
    assert np.abs(tr.deflection_mm).max() > 5
    np.testing.assert_allclose(tr.deflection_mm[::12], u_fine, atol=0.05)
