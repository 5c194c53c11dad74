"""Stereo rendering of the membrane testbed by ray casting through OpenCV's camera model.

Each (supersampled) pixel's ray comes from ``cv2.undistortPoints`` (iterated to convergence) of its centre, so
the images carry the cameras' lens distortion exactly as ``cv2.projectPoints`` models it.
A ray meets the deflected membrane where its height above the rim plane equals the
deflection at the point it reaches; that point is found by fixed-point iteration from the
ray's intersection with the rim plane (the map contracts by ``|grad u| tan(angle)``, far
below one here). The point's material coordinates ``(x, y)`` then give the marker pattern
(5 mm circles drawn in material coordinates, so a marker is the projection of a circle
lying on the deformed surface, not a flat image circle), and the surface normal gives the
shading: Lambertian with a Blinn-Phong specular lobe that makes occasional highlights.
Instruments are cylinders with a spherical tip, intersected analytically. The image is
rendered at ``ss`` x ``ss`` samples per pixel and area-averaged, then blurred slightly and
given Gaussian noise.
"""

from __future__ import annotations

import cv2
import numpy as np

from .scene import Camera

__all__ = ["pixel_rays", "MembraneScene", "render_chessboard", "finish_image", "ray_hits_rods"]

_UNDISTORT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)


def pixel_rays(cam: Camera, ss: int) -> np.ndarray:
    """Unit ray directions (world frame) of the ``ss x ss`` sub-pixel centres, shape (H ss, W ss, 3).

    Pixel (u, v) has its centre at integer coordinates (spec convention), so sub-pixel
    ``i`` of a row lies at ``(i + 0.5) / ss - 0.5``.
    """
    w, h = cam.size
    us = (np.arange(w * ss) + 0.5) / ss - 0.5
    vs = (np.arange(h * ss) + 0.5) / ss - 0.5
    uu, vv = np.meshgrid(us, vs)
    pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(pts, cam.K, cam.D, None, None, None, _UNDISTORT).reshape(-1, 2)
    d = np.column_stack([und, np.ones(len(und))])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return (d @ cam.R).reshape(h * ss, w * ss, 3)  # R^T d for each row vector d


def ray_hits_rods(origin: np.ndarray, dirs: np.ndarray, rods) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest positive hit of rays with rods (cylinder + spherical tip), world frame.

    Parameters
    ----------
    origin : ndarray of shape (3,)
    dirs : ndarray of shape (N, 3), unit
    rods : iterable of (tip (3,), axis (3,) unit from tip to handle, radius)

    Returns
    -------
    s : ndarray of shape (N,)
        Ray parameter of the hit, inf where none.
    normal : ndarray of shape (N, 3)
    which : ndarray of int, shape (N,)
        Index of the rod hit, -1 where none.
    """
    n = dirs.shape[0]
    best = np.full(n, np.inf)
    normal = np.zeros((n, 3))
    which = np.full(n, -1)
    for i, (tip, e, R) in enumerate(rods):
        w = origin - tip
        de, we = dirs @ e, w @ e
        dp = dirs - de[:, None] * e
        wp = w - we * e
        a = np.einsum("ij,ij->i", dp, dp)
        b = 2 * dp @ wp
        c = wp @ wp - R * R
        disc = b * b - 4 * a * c
        ok = (disc >= 0) & (a > 1e-12)
        s_cyl = np.full(n, np.inf)
        sq = np.sqrt(np.where(ok, disc, 0))
        s1 = (-b - sq) / np.where(ok, 2 * a, 1)
        along = we + s1 * de
        valid = ok & (s1 > 0) & (along >= 0)
        s_cyl[valid] = s1[valid]
        # spherical tip
        bs = 2 * dirs @ w
        cs = w @ w - R * R
        ds = bs * bs - 4 * cs
        oks = ds >= 0
        s2 = np.where(oks, (-bs - np.sqrt(np.where(oks, ds, 0))) / 2, np.inf)
        s2[s2 <= 0] = np.inf
        s_rod = np.minimum(s_cyl, s2)
        closer = s_rod < best
        if closer.any():
            p = origin + s_rod[closer, None] * dirs[closer]
            q = p - tip
            t_ax = np.clip(q @ e, 0, None)
            nn = q - t_ax[:, None] * e
            normal[closer] = nn / np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-12)
            best[closer] = s_rod[closer]
            which[closer] = i
    return best, normal, which


class MembraneScene:
    """Static per-camera geometry of the testbed; :meth:`render` draws one frame.

    Parameters
    ----------
    cam : Camera
    center, rotation : ndarray
        Rim centre (3,) and world -> membrane rotation (3, 3) (rows x, y, z).
    radius_mm : float
    marker_xy : ndarray of shape (M, 2)
    marker_radius_mm : float
    grid : (x_min, spacing, n)
        The square grid of material coordinates on which deflections are given, mm.
    ss : int
        Samples per pixel along each axis.
    light_world : ndarray of shape (3,)
        Light position, world frame.
    seed : int
        Seed of the static surface textures.
    aperture : {'shadow', 'dark_ring', 'bevel', 'flat'}
        The look of the plate at the rim: the rim's shadow on it (dark at the edge, brighter
        over 2 mm), a dark ring ``ring_mm`` wide then a bright bevel ``bevel_mm`` wide, the
        bevel alone, or nothing (the plate as it is up to the edge).
    plate_height_mm : float
        The plate's top surface lies this far above the rim plane (towards the cameras); the
        aperture's wall between them is dark, and it hides the membrane's edge from oblique views.
    light_gain, specular, shininess : float
        Exposure, strength and sharpness of the membrane's highlights.
    marker_style : {'disc', 'ring'}
        Filled discs, or printed annuli (inner radius 0.55 of the outer one).
    marker_contrast : float
        How dark the markers are (1: the default near-black print).
    texture : (grain_mm, mottle_mm, contrast) or None
        A markerless, tissue-like surface: no markers drawn (``marker_xy`` are then invisible
        points), the albedo modulated by a fine grain and a coarse mottle of these sizes (mm, the
        filtered noise's twice sigma) with this relative contrast, painted in material coordinates so
        that it moves with the membrane. The same texture in both cameras (seeded by ``texture_seed``).
    texture_seed : int
    wet_relief : float
        A wet surface's micro-relief: slopes of this size (a smoothed noise of about 2 mm, the same
        surface for both cameras) tilt the normal of the specular lobe only, so that glints sit
        where the relief faces the half vector: at other material points in each camera, moving as
        the membrane's own slope changes. 0: none.
    """

    def __init__(self, cam: Camera, center, rotation, radius_mm, marker_xy, marker_radius_mm, grid, *, ss=2,
                 light_world=(60.0, -90.0, -10.0), seed=0, aperture="shadow", ring_mm=0.9, bevel_mm=1.4,
                 plate_height_mm=0.0, light_gain=1.0, specular=0.55, shininess=120.0, marker_style="disc",
                 marker_contrast=1.0, texture=None, texture_seed=0, wet_relief=0.0):
        self.cam, self.ss, self.a = cam, ss, float(radius_mm)
        self.center, self.Rm = np.asarray(center, float), np.asarray(rotation, float)
        self.grid_min, self.grid_step, self.grid_n = grid
        n = self.grid_n
        dirs = pixel_rays(cam, ss)
        self.dirs_world = dirs
        # each ray in membrane coordinates: its rim-plane hit (x0, y0) and slope g = d_xy / d_z,
        # so that the ray is at height h above the plane at (x0, y0) + h g
        O_m = self.Rm @ (cam.center - self.center)
        d_m = dirs @ self.Rm.T
        s0 = -O_m[2] / d_m[..., 2]
        x0, y0 = O_m[0] + s0 * d_m[..., 0], O_m[1] + s0 * d_m[..., 1]
        self.O_m, self.dz = O_m, d_m[..., 2]
        self._mx0 = ((x0 - self.grid_min) / self.grid_step).astype(np.float32)
        self._my0 = ((y0 - self.grid_min) / self.grid_step).astype(np.float32)
        self._gmx = (d_m[..., 0] / d_m[..., 2] / self.grid_step).astype(np.float32)
        self._gmy = (d_m[..., 1] / d_m[..., 2] / self.grid_step).astype(np.float32)
        # static appearance in material coordinates: albedo with the markers, the aperture,
        # both with anti-aliased edges (a ramp one sample footprint wide)
        rng = np.random.default_rng(seed)
        g = self.grid_min + self.grid_step * np.arange(n)
        X, Y = np.meshgrid(g, g)
        f = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
        ramp = float(np.linalg.norm(cam.center - self.center)) / (f * ss)
        d_marker = np.full((n, n), np.inf)
        for cx, cy in np.asarray(marker_xy):
            d_marker = np.minimum(d_marker, np.hypot(X - cx, Y - cy))
        cover = np.clip(0.5 - (d_marker - marker_radius_mm) / ramp, 0, 1)
        if marker_style == "ring":
            cover = cover * np.clip(0.5 + (d_marker - 0.55 * marker_radius_mm) / ramp, 0, 1)
        tex = cv2.GaussianBlur(rng.normal(0, 1, (n, n)).astype(np.float32), (0, 0), 6)
        tex = 1 + 0.03 * tex / max(float(tex.std()), 1e-6)
        if texture is not None:         # markerless: the surface's own texture, the same seen from both cameras
            grain_mm, mottle_mm, contrast = (float(v) for v in texture)
            trng = np.random.default_rng(texture_seed)
            parts = []
            for size_mm in (grain_mm, mottle_mm):
                sigma = 0.5 * size_mm / self.grid_step
                layer = cv2.GaussianBlur(trng.normal(0, 1, (n, n)).astype(np.float32), (0, 0), sigma)
                parts.append(layer / max(float(layer.std()), 1e-6))
            tissue = 0.75 * parts[0] + 0.65 * parts[1]
            tex = tex * np.clip(1 + contrast * tissue, 0.2, 2.0)
            cover = np.zeros_like(cover)
        self.cover = cover.astype(np.float32)
        self.albedo = (tex * (0.78 - 0.71 * min(marker_contrast, 1.09) * cover)).astype(np.float32)
        self.relief_x = self.relief_y = np.float32(0.0)
        if wet_relief > 0:
            h = cv2.GaussianBlur(np.random.default_rng(texture_seed + 1).normal(0, 1, (n, n)).astype(np.float32),
                                 (0, 0), 1.0 / self.grid_step)
            gy, gx = np.gradient(h)
            scale = float(wet_relief) / max(float(np.hypot(gx, gy).std()), 1e-9)
            self.relief_x, self.relief_y = (scale * gx).astype(np.float32), (scale * gy).astype(np.float32)
        self.light_gain, self.specular, self.shininess = float(light_gain), float(specular), float(shininess)
        self.disk = np.clip(0.5 + (self.a - np.hypot(X, Y)) / ramp, 0, 1).astype(np.float32)
        L = self.Rm @ (np.asarray(light_world, float) - self.center)
        self.light = (L / np.linalg.norm(L)).astype(np.float32)
        V = O_m / np.linalg.norm(O_m)
        Hv = V + self.light
        self.half = (Hv / np.linalg.norm(Hv)).astype(np.float32)
        # the plate: brushed metal in plate coordinates, with the rim's shadow (static per pixel)
        m = 2 * n
        brushed = cv2.GaussianBlur(rng.normal(0, 1, (m, m)).astype(np.float32), (0, 0), sigmaX=25, sigmaY=0.8)
        brushed = 1 + 0.08 * brushed / max(float(brushed.std()), 1e-6)
        big_min, big_step = 2 * self.grid_min, -4 * self.grid_min / (m - 1)  # spans [2 g_min, -2 g_min]
        plate_tex = cv2.remap(brushed, ((x0 - big_min) / big_step).astype(np.float32),
                              ((y0 - big_min) / big_step).astype(np.float32), cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REFLECT)
        h_p = float(plate_height_mm)
        xt, yt = x0 + h_p * d_m[..., 0] / d_m[..., 2], y0 + h_p * d_m[..., 1] / d_m[..., 2]   # on the plate's top
        r_top = np.hypot(xt, yt) - self.a
        if aperture == "shadow":
            edge = np.clip(r_top / 2.0, 0, 1) * 0.7 + 0.3
        elif aperture == "dark_ring":
            edge = np.where(r_top < ring_mm, 0.25, np.where(r_top < ring_mm + bevel_mm, 2.3, 1.0))
        elif aperture == "bevel":
            edge = np.where(r_top < bevel_mm, 2.3, 1.0)
        else:
            edge = np.ones_like(r_top)
        self._plate = (light_gain * 0.33 * plate_tex * (0.25 + 0.75 * self.light[2]) * edge).astype(np.float32)
        # a thick plate: rays through its opening (inside the rim at the top) that meet the
        # membrane's plane outside the rim hit the aperture's wall
        self._thick = h_p > 0
        if self._thick:
            self._top_inside = np.clip(0.5 - r_top / ramp, 0, 1).astype(np.float32)
            self._wall = np.float32(0.06 * light_gain)

    def _lookup(self, img: np.ndarray, mx: np.ndarray, my: np.ndarray, border: float = 0.0) -> np.ndarray:
        """Bilinear look-up of a grid image at map coordinates (grid units)."""
        return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=border)

    def surface_points(self, u_grid: np.ndarray, iterations: int = 3):
        """Map coordinates ``(mx, my)`` of the material point where each ray meets the surface,
        and its height ``h`` above the rim plane (fixed-point iteration, see module docstring)."""
        mx, my = self._mx0, self._my0
        for _ in range(iterations):
            h = self._lookup(u_grid, mx, my)
            mx = self._mx0 + h * self._gmx
            my = self._my0 + h * self._gmy
        return mx, my, self._lookup(u_grid, mx, my)

    def shade(self, ux_grid: np.ndarray, uy_grid: np.ndarray) -> np.ndarray:
        """Radiance of the membrane on the material grid for the deflection slopes ``ux, uy``.

        Lambertian with a Blinn-Phong lobe; the half vector is the one at the membrane centre
        for this camera (a highlight's exact position is approximate, its presence is what
        matters)."""
        inv = 1.0 / np.sqrt(ux_grid * ux_grid + uy_grid * uy_grid + 1)
        Lx, Ly, Lz = self.light
        Hx, Hy, Hz = self.half
        lambert = np.clip((Lz - ux_grid * Lx - uy_grid * Ly) * inv, 0, None)
        sx, sy = ux_grid + self.relief_x, uy_grid + self.relief_y
        spec = np.clip((Hz - sx * Hx - sy * Hy) / np.sqrt(sx * sx + sy * sy + 1), 0, None) ** self.shininess
        return self.light_gain * (self.albedo * (0.25 + 0.75 * lambert) + self.specular * spec * (1 - 0.6 * self.cover))

    def render(self, u_grid: np.ndarray, ux_grid: np.ndarray, uy_grid: np.ndarray, rods=()) -> np.ndarray:
        """Linear intensity in [0, 1+] of shape (H ss, W ss), float32."""
        mx, my, h = self.surface_points(u_grid)
        radiance = self._lookup(self.shade(ux_grid, uy_grid), mx, my)
        inside = self._lookup(self.disk, mx, my)
        if self._thick:
            below = self._wall + inside * (radiance - self._wall)          # the membrane, or the wall
            img = self._plate + self._top_inside * (below - self._plate)
        else:
            img = self._plate + inside * (radiance - self._plate)
        if rods:
            img = self._draw_rods(img, h, rods)
        return img

    def _draw_rods(self, img: np.ndarray, h: np.ndarray, rods) -> np.ndarray:
        H, W = img.shape
        cam, ss = self.cam, self.ss
        f = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
        Lw = self.Rm.T @ self.light
        for tip, e, R in rods:
            # the projected axis (from the tip to where it leaves the view), in sub-pixels
            s_axis = np.linspace(0.0, 400.0, 41)
            pts = tip + s_axis[:, None] * e
            depth = (pts - cam.center) @ cam.R[2]
            front = depth > 20.0
            if not front.any():
                continue
            uv = cv2.projectPoints(pts[front].reshape(-1, 1, 3), cv2.Rodrigues(cam.R)[0], cam.t, cam.K,
                                   cam.D)[0].reshape(-1, 2)
            uv = (uv + 0.5) * ss - 0.5
            widths = ss * (f * R / depth[front] + 4.0)
            seen = (uv[:, 0] > -widths) & (uv[:, 0] < W + widths) & (uv[:, 1] > -widths) & (uv[:, 1] < H + widths)
            seen = np.convolve(seen, [1, 1, 1], mode="same") > 0   # keep the segments that enter the view
            if not seen.any():
                continue
            uv, widths = uv[seen], widths[seen]
            lo = np.floor((uv - widths[:, None]).min(axis=0)).astype(int)
            hi = np.ceil((uv + widths[:, None]).max(axis=0)).astype(int)
            x0, y0 = max(lo[0], 0), max(lo[1], 0)
            x1, y1 = min(hi[0], W), min(hi[1], H)
            if x1 <= x0 or y1 <= y0:
                continue
            # the sub-pixels within a band around the projected axis (rasterised by OpenCV)
            mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
            pts_px = np.rint((uv - [x0, y0]) * 4).astype(np.int32)
            for A, B, wdt in zip(pts_px[:-1], pts_px[1:], np.maximum(widths[:-1], widths[1:])):
                cv2.line(mask, (int(A[0]), int(A[1])), (int(B[0]), int(B[1])), 255, int(np.ceil(2 * wdt)), shift=2)
            band = np.flatnonzero(mask)
            if band.size == 0:
                continue
            iy, ix = np.divmod(band, x1 - x0)
            iy += y0
            ix += x0
            d = self.dirs_world[iy, ix]
            s, nrm, which = ray_hits_rods(cam.center, d, [(tip, e, R)])
            s_mem = (h[iy, ix] - self.O_m[2]) / self.dz[iy, ix]
            hit = (which >= 0) & (s < s_mem)
            if not hit.any():
                continue
            n = nrm[hit]
            lam = np.clip(n @ Lw, 0, None)
            hv = Lw - d[hit]
            hv /= np.linalg.norm(hv, axis=1, keepdims=True)
            spec = np.clip(np.einsum("ij,ij->i", n, hv), 0, None) ** 40
            img[iy[hit], ix[hit]] = 0.18 + 0.35 * lam + 0.6 * spec
        return img


def finish_image(linear: np.ndarray, ss: int, size, *, blur_px: float, noise_gray: float,
                 rng: np.random.Generator) -> np.ndarray:
    """Area-average the sub-pixels, blur, add noise, quantise to uint8."""
    img = cv2.resize(linear, size, interpolation=cv2.INTER_AREA) if ss > 1 else linear
    img = 255.0 * img
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    img = img + rng.normal(0, noise_gray, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render_chessboard(cam: Camera, rays: np.ndarray, R_board: np.ndarray, t_board: np.ndarray, cols: int, rows: int,
                      square_mm: float, ss: int) -> np.ndarray:
    """A chessboard with ``cols x rows`` inner corners at ``(i s, j s, 0)`` in board coordinates
    (``X_world = R_board X_board + t_board``), a white margin of one square, on a grey
    background. Linear intensity, sub-pixel resolution."""
    d_b = rays @ R_board        # R_board^T d
    O_b = R_board.T @ (cam.center - t_board)
    s = -O_b[2] / d_b[..., 2]
    bx = O_b[0] + s * d_b[..., 0]
    by = O_b[1] + s * d_b[..., 1]
    i = np.floor(bx / square_mm)
    j = np.floor(by / square_mm)
    dark = ((i + j) % 2 == 0)
    on_squares = (bx >= -square_mm) & (bx < cols * square_mm) & (by >= -square_mm) & (by < rows * square_mm)
    on_board = (bx >= -2 * square_mm) & (bx < (cols + 1) * square_mm) & (by >= -2 * square_mm) & (by < (rows + 1) * square_mm)
    img = np.full(bx.shape, 0.45, np.float32)
    img[on_board & (s > 0)] = 0.92
    img[on_squares & dark & (s > 0)] = 0.08
    return img


def board_pose(rng: np.random.Generator, target: np.ndarray, cols: int, rows: int, square: float):
    """A random board pose: tilted up to ~30 degrees, centred near ``target``."""
    ax = rng.uniform(-0.5, 0.5, 3) * np.array([1.0, 1.0, 0.6])
    R = cv2.Rodrigues(ax)[0] @ np.diag([1.0, 1.0, 1.0])
    centre_b = np.array([(cols - 1) * square / 2, (rows - 1) * square / 2, 0.0])
    offset = np.array([rng.uniform(-25, 25), rng.uniform(-25, 25), rng.uniform(-60, 40)])
    t = target + offset - R @ centre_b
    return R, t

