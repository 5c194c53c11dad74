"""A textured plane seen by two pinhole cameras, drawn by ray casting (independent of the tracker):
the test scene of the texture tracker and its compiled core."""

import numpy as np
from scipy.ndimage import gaussian_filter, map_coordinates

from formats import MembraneFrame
from formats.calibration import StereoCalibration


def rig(size=320, f=667.0, baseline=80.0):
    """Two cameras 300 mm from a tilted plane in front of the left one, the right one toed in to it, no
    distortion: ``(calibration, membrane frame)``."""
    c = size / 2
    K = np.array([[f, 0, c], [0, f, c], [0, 0, 1.0]])
    a = np.arctan2(baseline, 300.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])   # rows: its axes in the world
    centre_right = np.array([baseline, 0.0, 0.0])
    T = -R @ centre_right
    cal = StereoCalibration(K, np.zeros(5), K.copy(), np.zeros(5), R, T, (size, size))
    frame = MembraneFrame.from_plane([0.0, 0.0, 300.0], [0.05, -0.04, -1.0], 60.0)
    return cal, frame


def texture(seed=0, n=801, extent=70.0, grain_mm=1.0, contrast=0.3):
    """A tissue-like albedo on a grid over [-extent, extent] mm: ``f(x, y) -> gray level``."""
    rng = np.random.default_rng(seed)
    step = 2 * extent / (n - 1)
    g = gaussian_filter(rng.normal(size=(n, n)), 0.5 * grain_mm / step)
    m = gaussian_filter(rng.normal(size=(n, n)), 3.0 / step)
    img = 120 * (1 + contrast * (0.75 * g / g.std() + 0.65 * m / m.std()))

    def at(x, y):
        return map_coordinates(img, [(y + extent) / step, (x + extent) / step], order=1, mode="nearest")

    return at


def render(cal, frame, u_of_xy, albedo, side, *, noise=0.0, seed=0, occluder=None):
    """The image of the membrane deflected by ``u_of_xy(x, y)`` (mm, along the normal) in camera
    ``side``: each pixel's ray meets the surface (fixed-point iterations on the deflection), and
    shows the albedo there. ``occluder(u_px, v_px) -> mask`` paints a flat dark tool in front."""
    w, h = cal.image_size
    K = cal.K1 if side == "left" else cal.K2
    R = np.eye(3) if side == "left" else cal.R
    centre = np.zeros(3) if side == "left" else -cal.R.T @ cal.T
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], axis=-1) @ R  # world
    Rm = frame.rotation()
    o = Rm @ (centre - frame.center_mm)
    d = rays @ Rm.T
    u = np.zeros(uu.shape)
    for _ in range(6):
        s = (u - o[2]) / d[..., 2]
        x, y = o[0] + s * d[..., 0], o[1] + s * d[..., 1]
        u = u_of_xy(x, y)
    s = (u - o[2]) / d[..., 2]
    x, y = o[0] + s * d[..., 0], o[1] + s * d[..., 1]
    img = albedo(x.ravel(), y.ravel()).reshape(uu.shape)
    img = np.where(np.hypot(x, y) <= frame.radius_mm, img, 60.0)
    if occluder is not None:
        img = np.where(occluder(uu, vv), 30.0, img)
    if noise:
        img = img + np.random.default_rng(seed).normal(0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def bump(amplitude):
    """A smooth deflection (mm) of the membrane: a raised cosine bump off-centre."""
    def u(x, y):
        r = np.hypot(x - 10, y + 5)
        return amplitude * np.where(r < 70, 0.5 * (1 + np.cos(np.pi * r / 70)), 0.0)
    return u
