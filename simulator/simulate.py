"""``membrane simulate``: a synthetic stereo recording of the pulsating membrane, with truth.

Writes a recording directory in the format of ``shared/spec/recording-format.md``:
``recording.json``, ``left/%06d.png``, ``right/%06d.png``, ``calibration.yaml`` (the true
cameras), ``calibration/left_NN.png`` / ``right_NN.png`` (chessboard pairs rendered through
the same cameras) and ``truth.npz`` (with per-frame, per-camera visibility computed
geometrically, and, as extra arrays, the instruments and specular highlights).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from common.progress import Progress
from formats import MembraneFrame, write_npz_atomic, write_text_atomic
from formats.calibration import StereoCalibration, save_calibration

from .physics import MembraneFem, disk_fem_mesh
from .render import MembraneScene, board_pose, finish_image, pixel_rays, ray_hits_rods, render_chessboard
from .scene import (
    Camera,
    Excitation,
    SimPreset,
    heart_pulse_coefficients,
    load_shape_function,
    make_cameras,
    make_instruments,
    membrane_pose,
    place_markers,
    sim_preset,
)

__all__ = ["simulate_recording", "SimulatedScene", "build_scene", "marker_visibility", "run_physics",
           "RENDER_SUPERSAMPLING"]

#: Samples per pixel along each axis when rendering frames.
RENDER_SUPERSAMPLING = 2
_GRID_STEP = 0.25


class SimulatedScene:
    """Everything static about one simulated recording (picklable, for the render workers)."""

    def __init__(self, p: SimPreset, seed: int):
        rng = np.random.default_rng(seed)
        self.preset, self.seed = p, seed
        center, normal = membrane_pose(p)
        self.frame = MembraneFrame.from_plane(center, normal, p.radius_mm)
        self.cameras: tuple[Camera, Camera] = make_cameras(p)
        self.marker_xy = place_markers(p, rng)
        if p.surface != "markers":         # points of interest: written to recording.json to the micrometre
            self.marker_xy = np.round(self.marker_xy, 3)
        self.instruments = make_instruments(p, rng)
        self.mesh = disk_fem_mesh(p.radius_mm, p.fem_h_mm)
        ext = p.radius_mm + 3.0
        n = int(np.ceil(2 * ext / _GRID_STEP)) + 1
        self.grid = (-ext, _GRID_STEP, n)

    def rods_world(self, t: float):
        """``(tip, unit axis towards the handle, radius)`` of each instrument at time ``t``, world frame."""
        out = []
        R = self.frame.rotation()
        for ins in self.instruments:
            tip_m, back_m = ins.segment(t, self.preset.radius_mm)
            out.append((self.frame.to_world(tip_m[:2], tip_m[2]), R.T @ back_m, ins.radius_mm))
        return out


def build_scene(preset_name: str, seed: int = 0, **overrides) -> SimulatedScene:
    return SimulatedScene(sim_preset(preset_name, **overrides), seed)


def run_physics(scene: SimulatedScene, t: np.ndarray, *, progress: bool = True) -> tuple[np.ndarray, Excitation]:
    """Nodal deflections (F, V) at the frame times, after a spin-up from the periodic steady state."""
    p = scene.preset
    coeffs = heart_pulse_coefficients(p.n_harmonics, p.pressure_amplitude)
    duration = float(t[-1]) if t.size > 1 else 1.0
    exc = Excitation(coeffs, p.heart_hz, p.heart_hz_end if p.heart_hz_end is not None else p.heart_hz, duration,
                     p.respiration_hz, p.respiration_depth)
    X = load_shape_function(p)(scene.mesh.nodes)
    dt = 1.0 / (p.fps * p.substeps)
    fem = MembraneFem(scene.mesh, mu=p.mu, d=p.d, rho=p.rho, shape=X, dt=dt)
    n_spin = int(round(p.spin_up_s / dt))
    fem.start_periodic(-n_spin * dt, 2 * np.pi * p.heart_hz, coeffs)
    for i in range(n_spin):
        fem.step(float(exc(fem.t + dt)))
    fields = np.empty((t.size, scene.mesh.nodes.shape[0]))
    report = Progress("physics") if progress else None
    for k, tk in enumerate(t):
        while fem.t < tk - 0.5 * dt:
            fem.step(float(exc(fem.t + dt)))
        fields[k] = fem.field()
        if report is not None and (k % 50 == 0 or k == t.size - 1):
            report(k + 1, t.size)
    return fields, exc


def _surface_world(scene: SimulatedScene, interp, field: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return scene.frame.to_world(xy, interp @ field)


def marker_visibility(scene: SimulatedScene, field: np.ndarray, t: float, *, samples: int = 16, interp=None):
    """Per marker and camera: wholly visible (every sample of its rim and its centre in view,
    not behind an instrument, not behind the plate). Returns ``(visible_left, visible_right)``."""
    p = scene.preset
    r = 0.5 * p.marker_diameter_mm
    ang = 2 * np.pi * np.arange(samples) / samples
    offs = np.vstack([[0.0, 0.0], np.column_stack([r * np.cos(ang), r * np.sin(ang)])])
    xy = (scene.marker_xy[:, None, :] + offs[None]).reshape(-1, 2)
    if interp is None:
        interp = scene.mesh.interpolation(xy)
    P = _surface_world(scene, interp, field, xy)
    rods = scene.rods_world(t)
    out = []
    for cam in scene.cameras:
        w, h = cam.size
        uv = cv2.projectPoints(P.reshape(-1, 1, 3), cv2.Rodrigues(cam.R)[0], cam.t, cam.K, cam.D)[0].reshape(-1, 2)
        in_view = (uv[:, 0] >= 0.5) & (uv[:, 0] <= w - 1.5) & (uv[:, 1] >= 0.5) & (uv[:, 1] <= h - 1.5)
        in_view &= ((P - cam.center) @ cam.R[2]) > 0
        vec = P - cam.center
        dist = np.linalg.norm(vec, axis=1)
        dirs = vec / dist[:, None]
        s, _, _ = ray_hits_rods(cam.center, dirs, rods)
        free = s >= dist - 1e-6
        # behind the plate: the ray crosses the plate's top (the rim plane for a thin plate)
        # outside the aperture before the point
        O_m = scene.frame.rotation() @ (cam.center - scene.frame.center_mm)
        d_m = dirs @ scene.frame.rotation().T
        s_plane = (p.plate_height_mm - O_m[2]) / d_m[:, 2]
        cross = O_m[:2] + s_plane[:, None] * d_m[:, :2]
        behind = (s_plane < dist) & (np.hypot(cross[:, 0], cross[:, 1]) > p.radius_mm)
        ok = (in_view & free & ~behind).reshape(len(scene.marker_xy), -1)
        out.append(ok.all(axis=1))
    return out[0], out[1]


_WORKER: dict = {}


def _init_worker(scene: SimulatedScene, out_dir: str, seed: int) -> None:
    """Per render process: the static per-camera geometry, built once."""
    cv2.setNumThreads(1)
    p = scene.preset
    gmin, step, n = scene.grid
    g = gmin + step * np.arange(n)
    X, Y = np.meshgrid(g, g)
    _WORKER.update(
        scene=scene, out_dir=out_dir, seed=seed,
        views=[MembraneScene(cam, scene.frame.center_mm, scene.frame.rotation(), p.radius_mm, scene.marker_xy,
                             0.5 * p.marker_diameter_mm, scene.grid, ss=RENDER_SUPERSAMPLING, seed=seed + 11 * i,
                             aperture=p.aperture, ring_mm=p.ring_mm, bevel_mm=p.bevel_mm,
                             plate_height_mm=p.plate_height_mm, light_gain=p.light_gain, specular=p.specular,
                             shininess=p.shininess, marker_style=p.marker_style, marker_contrast=p.marker_contrast,
                             texture=None if p.surface == "markers" else (p.texture_grain_mm, p.texture_mottle_mm,
                                                                          p.texture_contrast),
                             texture_seed=seed + 101, wet_relief=p.wet_relief)
               for i, cam in enumerate(scene.cameras)],
        I_grid=scene.mesh.interpolation(np.column_stack([X.ravel(), Y.ravel()])),
    )


def _render_chunk(args) -> int:
    fields, times, frame_ids = args
    scene, views, out_dir = _WORKER["scene"], _WORKER["views"], _WORKER["out_dir"]
    p = scene.preset
    _, step, n = scene.grid
    rng = np.random.default_rng([_WORKER["seed"], int(frame_ids[0])])
    for field, tk, k in zip(fields, times, frame_ids):
        u = (_WORKER["I_grid"] @ field).reshape(n, n).astype(np.float32)
        uy, ux = np.gradient(u, step)
        rods = scene.rods_world(float(tk))
        for side, view in zip(("left", "right"), views):
            lin = view.render(u, ux, uy, rods)
            img = finish_image(lin, RENDER_SUPERSAMPLING, p.image_size, blur_px=p.blur_px, noise_gray=p.noise_gray, rng=rng)
            cv2.imwrite(os.path.join(out_dir, side, f"{k:06d}.png"), img)
    return len(frame_ids)


def _render_calibration(scene: SimulatedScene, out_dir: Path, seed: int) -> int:
    p = scene.preset
    cols, rows, sq = p.board
    rng = np.random.default_rng(seed + 1000)
    ss = 4
    rays = [pixel_rays(cam, ss) for cam in scene.cameras]
    target = scene.frame.center_mm + 20 * scene.frame.normal
    corners_b = np.array([[i * sq, j * sq, 0.0] for j in (-1.5, rows + 0.5) for i in (-1.5, cols + 0.5)])
    written, attempts = 0, 0
    poses_R, poses_t = [], []
    while written < p.calibration_pairs and attempts < 500:
        attempts += 1
        R, t = board_pose(rng, target, cols, rows, sq)
        ok = True
        for cam in scene.cameras:
            Pw = corners_b @ R.T + t
            if np.any((Pw - cam.center) @ cam.R[2] < 50):
                ok = False
                break
            uv = cv2.projectPoints(Pw.reshape(-1, 1, 3), cv2.Rodrigues(cam.R)[0], cam.t, cam.K, cam.D)[0].reshape(-1, 2)
            w, h = cam.size
            if uv.min() < 8 or uv[:, 0].max() > w - 9 or uv[:, 1].max() > h - 9:
                ok = False
                break
        if not ok:
            continue
        for side, cam, ray in zip(("left", "right"), scene.cameras, rays):
            lin = render_chessboard(cam, ray, R, t, cols, rows, sq, ss)
            img = finish_image(lin, ss, p.image_size, blur_px=p.blur_px, noise_gray=p.noise_gray, rng=rng)
            cv2.imwrite(str(out_dir / f"{side}_{written:02d}.png"), img)
        poses_R.append(R)
        poses_t.append(t)
        written += 1
    # the true board poses (X_world = R X_board + t), an extra file for checking calibrations
    np.savez(out_dir / "board_poses.npz", R=np.array(poses_R), t=np.array(poses_t), cols=cols, rows=rows, square_mm=sq)
    return written


def simulate_recording(out_dir, *, preset_name: str = "paper", seconds: float = 20.0, seed: int = 0,
                       workers: int = 2, progress: bool = True, **overrides) -> Path:
    """Generate a recording directory; returns its path."""
    if not (np.isfinite(seconds) and seconds > 0):
        raise ValueError(f"seconds must be > 0, got {seconds!r}")
    scene = build_scene(preset_name, seed, **overrides)
    p = scene.preset
    out = Path(out_dir)
    if (out / "recording.json").exists():
        raise ValueError(f"{out}: a recording is already there (remove it or choose another --out)")
    for sub in ("left", "right", "calibration"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    n_frames = max(2, int(round(seconds * p.fps)))
    t = np.arange(n_frames) / p.fps
    t_start = time.perf_counter()
    fields, exc = run_physics(scene, t, progress=progress)
    # truth at the marker centres, and visibility
    interp_c = scene.mesh.interpolation(scene.marker_xy)
    deflection = fields @ interp_c.T.toarray()
    position = scene.frame.to_world(np.broadcast_to(scene.marker_xy, deflection.shape + (2,)), deflection)
    samples = 16
    r = 0.5 * p.marker_diameter_mm
    ang = 2 * np.pi * np.arange(samples) / samples
    offs = np.vstack([[0.0, 0.0], np.column_stack([r * np.cos(ang), r * np.sin(ang)])])
    interp_s = scene.mesh.interpolation((scene.marker_xy[:, None, :] + offs[None]).reshape(-1, 2))
    vis_l = np.empty((n_frames, p.n_markers), bool)
    vis_r = np.empty_like(vis_l)
    for k in range(n_frames):
        vis_l[k], vis_r[k] = marker_visibility(scene, fields[k], float(t[k]), samples=samples, interp=interp_s)
    # rendering, in parallel chunks
    report = Progress("render") if progress else None
    chunks = np.array_split(np.arange(n_frames), max(1, min(n_frames // 8, 400)))
    jobs = [(fields[c], t[c], c) for c in chunks]
    done = 0
    if workers > 1:
        # forkserver, not fork: forking a process whose OpenCV or BLAS thread pools are running
        # can deadlock the children (seen when tests had used cv2 before simulating).
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("forkserver"), initializer=_init_worker,
                                 initargs=(scene, str(out), seed)) as pool:
            for n in pool.map(_render_chunk, jobs):
                done += n
                if report is not None:
                    report(done, n_frames)
    else:
        _init_worker(scene, str(out), seed)
        for job in jobs:
            done += _render_chunk(job)
            if report is not None:
                report(done, n_frames)
    n_cal = _render_calibration(scene, out / "calibration", seed)
    left, right = scene.cameras
    R = right.R @ left.R.T
    T = right.t - R @ left.t
    save_calibration(out / "calibration.yaml", StereoCalibration(left.K, left.D, right.K, right.D, R, T, p.image_size))
    rods = np.array([[np.concatenate([tip, e, [rad]]) for tip, e, rad in scene.rods_world(float(tk))] for tk in t])
    write_npz_atomic(out / "truth.npz", dict(
        t=t, radius_mm=np.float64(p.radius_mm), membrane_center_mm=scene.frame.center_mm,
        membrane_normal=scene.frame.normal, membrane_x_axis=scene.frame.x_axis, marker_xy_mm=scene.marker_xy,
        position_mm=position, deflection_mm=deflection, visible_left=vis_l, visible_right=vis_r,
        pressure=exc(t), instruments=rods, fem_nodes_mm=scene.mesh.nodes, preset_json=np.array(json.dumps(
            {k: v for k, v in asdict(p).items() if k != "extra"}))))
    meta = {
        "format": "membrane-recording", "version": 1, "fps": p.fps, "frame_count": n_frames,
        "left": "left/%06d.png", "right": "right/%06d.png", "timestamps": None, "calibration": "calibration.yaml",
        "board": {"cols": p.board[0], "rows": p.board[1], "square_mm": p.board[2]},
        "membrane": ({"radius_mm": p.radius_mm, "marker_diameter_mm": p.marker_diameter_mm} if p.surface == "markers"
                     else {"radius_mm": p.radius_mm, "surface": "texture"}),
        **({} if p.surface == "markers" else {"points_xy_mm": np.round(scene.marker_xy, 3).tolist()}),
        "excitation_hz": p.heart_hz,
        "description": f"membrane simulate --preset {p.name} --seconds {seconds:g} --seed {seed}: {p.description}"
                       + (f" (overrides: {', '.join(f'{k}={v!r}' for k, v in sorted(overrides.items()))})"
                          if overrides else ""),
    }
    write_text_atomic(out / "recording.json", json.dumps(meta, indent=2) + "\n")
    if progress:
        hidden = ~(vis_l & vis_r)
        print(f"wrote {out}: {n_frames} frames, {n_cal} calibration pairs, {hidden.mean() * p.n_markers:.1f} of "
              f"{p.n_markers} markers hidden in at least one camera on average, "
              f"{time.perf_counter() - t_start:.1f} s", file=sys.stderr)
    return out
