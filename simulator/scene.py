"""What the simulator films: presets, cameras, the excitation, markers and instruments.

The ``paper`` preset is the testbed of Section IV-A: a membrane of radius 60 mm in a
circular aperture of a plate, pulsating at 0.653 Hz, 5 mm markers, two cameras of
320 x 320 px at 72 fps about 300 mm away (0.45 mm/px), material as the estimator's
``paper`` preset. ``drift`` lets the heart rate drift from 1.0 to 1.3 Hz with a
respiratory modulation and a stiffer material.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

#: The looks of the aperture's edge the renderer can draw (see simulator/render.py).
APERTURES = ("shadow", "dark_ring", "bevel", "flat")
MARKER_STYLES = ("disc", "ring")
SURFACES = ("markers", "texture")

__all__ = ["APERTURES", "MARKER_STYLES", "SURFACES", "TEXTURED_LOOKS", "ROBUSTNESS_MATRIX", "SimPreset", "SIM_PRESETS", "sim_preset", "Camera", "make_cameras", "heart_pulse_coefficients", "Excitation",
           "place_markers", "Instrument", "make_instruments", "membrane_pose"]


@dataclass(frozen=True)
class SimPreset:
    """Parameters of a synthetic recording (units mm, s, rad)."""

    name: str
    radius_mm: float = 60.0
    mu: float = 950.0
    d: float = 0.1
    rho: float = 0.08
    fps: float = 72.0
    image_size: tuple[int, int] = (320, 320)
    n_markers: int = 40
    marker_diameter_mm: float = 5.0
    marker_min_gap_mm: float = 10.0
    marker_max_r_frac: float = 0.86
    heart_hz: float = 0.653
    heart_hz_end: float | None = None            # linear drift of the rate to this value
    respiration_hz: float = 0.0
    respiration_depth: float = 0.0               # relative amplitude modulation
    pressure_amplitude: float = 6.0              # peak of the pulse, force units
    n_harmonics: int = 8
    load_shape: tuple[float, float, float, float] = (0.35, 0.25, -0.3, 0.45)  # bump weight, x0/a, y0/a, width/a
    distance_mm: float = 300.0
    baseline_mm: float = 80.0
    membrane_tilt_deg: float = 8.0
    focal_px: float = 667.0                      # 0.45 mm/px at 300 mm
    distortion: tuple[float, ...] = (-0.08, 0.05, 0.0005, -0.0003, 0.0)
    instruments: int = 2
    noise_gray: float = 1.5
    blur_px: float = 0.6
    spin_up_s: float = 6.0
    fem_h_mm: float = 1.5
    substeps: int = 4
    # what another lab's rig changes (the robustness matrix, benchmarks/robustness.py)
    aperture: str = "shadow"                     # the rim's look: shadow | dark_ring | bevel | flat
    ring_mm: float = 0.9                         # dark_ring: width of the dark ring beyond the rim
    bevel_mm: float = 1.4                        # dark_ring, bevel: width of the bright bevel
    plate_height_mm: float = 0.0                 # the plate's top surface above the rim plane (a thick plate)
    light_gain: float = 1.0                      # scales all radiance (exposure, lamp power)
    specular: float = 0.55                       # strength of the membrane's specular highlights
    shininess: float = 120.0                     # their sharpness (Blinn-Phong exponent)
    marker_style: str = "disc"                   # disc | ring (a printed annulus, inner radius 0.55 r)
    marker_contrast: float = 1.0                 # 1: near-black markers; 0.5: half as dark
    instrument_radius_scale: float = 1.0         # scales the rods' radii (8 and 6 mm)
    # a markerless surface: no markers are drawn; the membrane carries a tissue-like texture that moves
    # with it, and the markers' places are its points of interest (recording.json's points_xy_mm)
    surface: str = "markers"                     # markers | texture
    texture_grain_mm: float = 1.0                # the fine grain's size (a Gaussian-filtered noise's sigma x 2)
    texture_contrast: float = 0.25               # the grain's and the mottle's relative albedo modulation
    texture_mottle_mm: float = 6.0               # the coarse mottle's size
    wet_relief: float = 0.0                      # a wet surface's micro-relief slopes (glints; 0: none)
    calibration_pairs: int = 14
    board: tuple[int, int, float] = (8, 6, 10.0)  # inner corners per row, per column, square mm
    description: str = ""
    extra: dict = field(default_factory=dict)


SIM_PRESETS = {
    "paper": SimPreset(
        name="paper",
        description="the paper's testbed (Section IV-A): a = 60 mm, 0.653 Hz, 72 fps, 320x320, 40 markers of 5 mm",
    ),
    "drift": SimPreset(
        name="drift", mu=1500.0, d=0.15, rho=0.08, heart_hz=1.0, heart_hz_end=1.3, respiration_hz=0.25,
        respiration_depth=0.2, pressure_amplitude=9.0, load_shape=(0.5, -0.2, 0.25, 0.4),
        description="heart rate drifting 1.0 -> 1.3 Hz, respiratory modulation 0.25 Hz, stiffer material",
    ),
}


#: What a different lab's rig would change, as overrides of the ``paper`` preset: the rim's
#: look and the plate, lighting, the markers, the instruments, the optics and the frame rate
#: (benchmarks/robustness.py runs the whole pipeline on each).
ROBUSTNESS_MATRIX = {
    "paper": {},
    "dark ring + bevel": dict(aperture="dark_ring"),
    "bright bevel": dict(aperture="bevel"),
    "thick plate (3 mm), flat rim": dict(aperture="flat", plate_height_mm=3.0),
    "dim, strong highlights": dict(light_gain=0.6, specular=1.5, shininess=40.0),
    "small low-contrast markers": dict(marker_diameter_mm=3.5, marker_contrast=0.55),
    "ring markers": dict(marker_style="ring"),
    "three wide instruments": dict(instruments=3, instrument_radius_scale=1.4),
    "blur and noise": dict(blur_px=1.4, noise_gray=4.0),
    "240 px, 30 fps": dict(image_size=(240, 240), focal_px=500.0, fps=30.0),
    "hard": dict(instruments=3, instrument_radius_scale=1.6, marker_contrast=0.55, light_gain=0.8, noise_gray=3.0),
    # the shared development set's look (another renderer's, ../shared/data/foreign-paper-4s), as
    # far as ours can draw it: a dark aperture edge then a bright bevel, wet highlights, one wide
    # instrument, blur and noise (not its screws, brushed plate texture or vignetting)
    "foreign look": dict(aperture="dark_ring", specular=1.2, shininess=60.0, instruments=1,
                         instrument_radius_scale=1.3, blur_px=1.0, noise_gray=2.5),
}

#: Markerless, textured looks (:data:`SURFACES`): overrides of the ``paper`` preset, the instrument kept
#: in all. A fine grain; a low-contrast texture; a wet one, with strong, broad highlights that move with
#: the surface's slope. Also presets of ``membrane simulate`` and rows of the robustness matrix.
TEXTURED_LOOKS = {
    "texture fine grain": dict(surface="texture", texture_grain_mm=0.7, texture_contrast=0.25),
    "texture low contrast": dict(surface="texture", texture_grain_mm=1.0, texture_contrast=0.08, noise_gray=2.0),
    "texture wet": dict(surface="texture", texture_grain_mm=1.0, texture_contrast=0.2, specular=1.2,
                        shininess=600, wet_relief=0.1),
}
ROBUSTNESS_MATRIX.update(TEXTURED_LOOKS)
SIM_PRESETS.update({
    name.replace(" ", "-"): SimPreset(name=name.replace(" ", "-"), **look,
                                      description=f"the paper's testbed without markers: {name[8:]} texture")
    for name, look in TEXTURED_LOOKS.items()})


def sim_preset(name: str, **overrides) -> SimPreset:
    """A simulator preset by name, with fields overridden."""
    if name not in SIM_PRESETS:
        raise ValueError(f"unknown simulator preset {name!r}; known: {sorted(SIM_PRESETS)}")
    p = replace(SIM_PRESETS[name], **overrides)
    if p.aperture not in APERTURES:
        raise ValueError(f"aperture must be one of {APERTURES}, got {p.aperture!r}")
    if p.surface not in SURFACES:
        raise ValueError(f"surface must be one of {SURFACES}, got {p.surface!r}")
    for k in ("texture_grain_mm", "texture_mottle_mm"):
        if not (math.isfinite(getattr(p, k)) and getattr(p, k) > 0):
            raise ValueError(f"{k} must be a finite number > 0, got {getattr(p, k)!r}")
    if not (math.isfinite(p.texture_contrast) and 0 <= p.texture_contrast < 1):
        raise ValueError(f"texture_contrast must be in [0, 1), got {p.texture_contrast!r}")
    if p.marker_style not in MARKER_STYLES:
        raise ValueError(f"marker_style must be one of {MARKER_STYLES}, got {p.marker_style!r}")
    for k in ("ring_mm", "bevel_mm", "plate_height_mm", "specular"):
        if not (math.isfinite(getattr(p, k)) and getattr(p, k) >= 0):
            raise ValueError(f"{k} must be a finite number >= 0, got {getattr(p, k)!r}")
    for k in ("light_gain", "shininess", "marker_contrast", "instrument_radius_scale"):
        if not (math.isfinite(getattr(p, k)) and getattr(p, k) > 0):
            raise ValueError(f"{k} must be a finite number > 0, got {getattr(p, k)!r}")
    return p


# --------------------------------------------------------------------------- cameras
@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera with OpenCV distortion: ``X_cam = R X_world + t``."""

    K: np.ndarray
    D: np.ndarray
    R: np.ndarray
    t: np.ndarray
    size: tuple[int, int]

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t


def _look_at(center: np.ndarray, target: np.ndarray, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """Rotation world -> camera with z towards ``target`` and y roughly opposite ``up``."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(-np.asarray(up), z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def membrane_pose(p: SimPreset) -> tuple[np.ndarray, np.ndarray]:
    """Centre and unit normal (towards the cameras) of the rim plane, world frame."""
    center = np.array([2.0, -1.5, p.distance_mm])
    tilt = math.radians(p.membrane_tilt_deg)
    normal = np.array([0.3 * math.sin(tilt), math.sin(tilt), -math.cos(tilt)])
    return center, normal / np.linalg.norm(normal)


def make_cameras(p: SimPreset) -> tuple[Camera, Camera]:
    """The left camera is the world frame (looking along +z at the membrane); the right
    camera sits ``baseline_mm`` to its right and converges on the membrane centre."""
    w, h = p.image_size
    center, _ = membrane_pose(p)
    D = np.array(p.distortion, dtype=np.float64)
    K1 = np.array([[p.focal_px, 0, (w - 1) / 2 + 1.3], [0, p.focal_px * 1.002, (h - 1) / 2 - 0.8], [0, 0, 1]])
    K2 = np.array([[p.focal_px * 0.996, 0, (w - 1) / 2 - 1.1], [0, p.focal_px * 0.998, (h - 1) / 2 + 0.6], [0, 0, 1]])
    left = Camera(K1, D, np.eye(3), np.zeros(3), (w, h))
    c2 = np.array([p.baseline_mm, 0.3, 1.0])
    R2 = _look_at(c2, center)
    D2 = D * np.array([1.05, 0.9, -0.8, 1.2, 1.0][: D.size])
    right = Camera(K2, D2, R2, -R2 @ c2, (w, h))
    return left, right


# ------------------------------------------------------------------------- excitation
def heart_pulse_coefficients(n_harmonics: int, peak: float) -> np.ndarray:
    """Complex amplitudes ``P_j`` (j = 0..n) of a heart-like pulse: steep rise, slow relaxation.

    One period ``s in [0, 1)``: a raised-sine rise over 15 % of the period followed by an
    exponential relaxation; ``p(s) = Re sum_j P_j exp(2 pi i j s)``.
    """
    s = np.linspace(0, 1, 4096, endpoint=False)
    rise = 0.15
    pulse = np.where(s < rise, np.sin(0.5 * np.pi * s / rise) ** 2, np.exp(-(s - rise) / 0.2))
    pulse = peak * pulse / pulse.max()
    spec = np.fft.rfft(pulse) / s.size
    coeffs = np.empty(n_harmonics + 1, complex)
    coeffs[0] = spec[0].real
    coeffs[1:] = 2 * spec[1 : n_harmonics + 1]
    return coeffs


@dataclass(frozen=True, eq=False)
class Excitation:
    """The pressure ``p(t)``: the heart pulse at a (possibly drifting) rate with respiration.

    ``p(t) = (1 + depth sin(2 pi f_resp t)) Re sum_j P_j exp(i j phase(t))`` with
    ``phase(t) = 2 pi int_0^t f(s) ds``, ``f`` drifting linearly from ``f0`` at ``t = 0``
    to ``f1`` at ``t = duration``.
    """

    coeffs: np.ndarray
    f0: float
    f1: float
    duration: float
    resp_hz: float
    resp_depth: float

    def phase(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        rate = (self.f1 - self.f0) / max(self.duration, 1e-9)
        tc = np.clip(t, 0, self.duration)
        # before 0 and after the end the rate is constant
        ph = self.f0 * tc + 0.5 * rate * tc**2 + self.f0 * np.minimum(t, 0) + self.f1 * np.maximum(t - self.duration, 0)
        return 2 * np.pi * ph

    def __call__(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        j = np.arange(self.coeffs.size)
        pulse = np.real(np.exp(1j * np.multiply.outer(self.phase(t), j)) @ self.coeffs)
        return pulse * (1 + self.resp_depth * np.sin(2 * np.pi * self.resp_hz * t))

    @property
    def periodic(self) -> bool:
        return self.f0 == self.f1 and self.resp_depth == 0


def load_shape_function(p: SimPreset):
    """The non-uniform spatial load ``X(x, y)``: uniform pressure plus an off-centre bump."""
    w, x0, y0, s = p.load_shape
    a = p.radius_mm

    def X(xy):
        xy = np.asarray(xy)
        r2 = ((xy[..., 0] - x0 * a) ** 2 + (xy[..., 1] - y0 * a) ** 2) / (s * a) ** 2
        return 1.0 + w * np.exp(-0.5 * r2) + 0.1 * xy[..., 0] / a

    return X


# ---------------------------------------------------------------------------- markers
def place_markers(p: SimPreset, rng: np.random.Generator) -> np.ndarray:
    """``n_markers`` centres (x, y) inside ``marker_max_r_frac * a``, at least ``min_gap`` apart."""
    r_max = p.marker_max_r_frac * p.radius_mm
    pts: list[np.ndarray] = []
    for _ in range(200000):
        q = rng.uniform(-r_max, r_max, 2)
        if q @ q > r_max**2:
            continue
        if all(np.sum((q - o) ** 2) >= p.marker_min_gap_mm**2 for o in pts):
            pts.append(q)
            if len(pts) == p.n_markers:
                break
    if len(pts) < p.n_markers:
        raise ValueError(f"cannot place {p.n_markers} markers {p.marker_min_gap_mm} mm apart within r < {r_max:.1f} mm")
    pts_arr = np.array(pts)
    order = np.lexsort((pts_arr[:, 0], np.round(pts_arr[:, 1] / 15)))  # row-wise, for readable ids
    return pts_arr[order]


# ------------------------------------------------------------------------ instruments
@dataclass(frozen=True, eq=False)
class Instrument:
    """A rod of radius ``radius_mm`` whose tip moves in and out over the membrane.

    In membrane coordinates: the rod comes from the direction ``azimuth`` (rad) at the
    rim, points inwards and down at ``pitch``, its tip sweeping between ``reach_min`` and
    ``reach_max`` (fractions of the radius, from the rim inwards) with period
    ``period_s``, at height ``height_mm`` above the rim plane at the rim.
    """

    radius_mm: float
    azimuth: float
    height_mm: float
    pitch: float
    reach_min: float
    reach_max: float
    period_s: float
    phase: float
    sway: float

    def segment(self, t: float, a: float) -> tuple[np.ndarray, np.ndarray]:
        """``(tip, unit direction from the tip towards the handle)`` in membrane coordinates."""
        s = 0.5 * (1 - math.cos(2 * math.pi * t / self.period_s + self.phase))
        reach = self.reach_min + (self.reach_max - self.reach_min) * s
        az = self.azimuth + self.sway * math.sin(2 * math.pi * t / (1.7 * self.period_s) + 2 * self.phase)
        inward = -np.array([math.cos(az), math.sin(az), 0.0])
        back = np.array([-inward[0] * math.cos(self.pitch), -inward[1] * math.cos(self.pitch), math.sin(self.pitch)])
        rim_point = np.array([math.cos(az) * a, math.sin(az) * a, self.height_mm])
        tip = rim_point + back * (-reach * a / math.cos(self.pitch))
        return tip, back


def make_instruments(p: SimPreset, rng: np.random.Generator) -> list[Instrument]:
    out = []
    # Tuned so that on average about half of the markers are hidden in at least one camera
    # (the paper: 15 of 30 measurement points available): the first rod sweeps in and out
    # of view, the second stays over part of the membrane longer.
    for i in range(p.instruments):
        out.append(Instrument(
            radius_mm=(8.0 if i == 0 else 6.0) * p.instrument_radius_scale,
            azimuth=float(rng.uniform(-0.4, 0.4) + (0.3, 2.9, 1.6, 4.4)[i % 4]),
            height_mm=170.0 + 20.0 * i,
            pitch=math.radians(25 + 10 * i),
            reach_min=-0.3 if i == 0 else 0.2,
            reach_max=1.6 if i == 0 else 1.4,
            period_s=float(7.0 + 2.3 * i),
            phase=float(rng.uniform(0, 2 * np.pi)),
            sway=0.35,
        ))
    return out
