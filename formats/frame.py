"""The membrane frame of ``shared/spec/recording-format.md`` and conversions to and from it.

Origin at the centre of the rim circle; ``z`` the unit normal of the rim plane pointing
towards the cameras (``z . (0 - centre) > 0``, the left camera at the world origin);
``x`` the left camera's x axis projected into the rim plane and normalised; ``y = z x x``.
Deflection is the signed distance from the rim plane along ``z``; a point's membrane
coordinates ``(x, y)`` come from its projection into the plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["MembraneFrame", "fit_frame_to_points", "DEFAULT_RADIUS_MARGIN"]

#: Radius of a fitted frame, as a multiple of the largest marker distance from the centre.
DEFAULT_RADIUS_MARGIN = 1.25


def _unit(v, name: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be a finite 3-vector, got {v!r}")
    n = np.linalg.norm(v)
    if n < 1e-12:
        raise ValueError(f"{name} must not be zero")
    return v / n


@dataclass(frozen=True, eq=False)
class MembraneFrame:
    """Membrane frame in world (left-camera) coordinates, mm.

    Attributes
    ----------
    center_mm, normal, x_axis : ndarray of shape (3,)
    radius_mm : float
    """

    center_mm: np.ndarray
    normal: np.ndarray
    x_axis: np.ndarray
    radius_mm: float

    def __post_init__(self):
        c = np.asarray(self.center_mm, dtype=np.float64).reshape(-1)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ValueError(f"membrane_center_mm must be a finite 3-vector, got {self.center_mm!r}")
        n, x = _unit(self.normal, "membrane_normal"), _unit(self.x_axis, "membrane_x_axis")
        if abs(n @ x) > 1e-6:
            raise ValueError(f"membrane_x_axis is not perpendicular to membrane_normal (dot = {n @ x:.3g})")
        if not (np.isfinite(self.radius_mm) and self.radius_mm > 0):
            raise ValueError(f"radius_mm must be > 0, got {self.radius_mm!r}")
        object.__setattr__(self, "center_mm", c)
        object.__setattr__(self, "normal", n)
        object.__setattr__(self, "x_axis", x)
        object.__setattr__(self, "radius_mm", float(self.radius_mm))
        object.__setattr__(self, "_R", np.stack([x, np.cross(n, x), n]))

    @classmethod
    def from_plane(cls, center_mm, normal, radius_mm: float) -> "MembraneFrame":
        """The spec's frame for a rim circle: orient ``normal`` to the cameras, derive ``x``."""
        c = np.asarray(center_mm, dtype=np.float64)
        n = _unit(normal, "membrane_normal")
        if n @ (-c) < 0:
            n = -n
        x = np.array([1.0, 0.0, 0.0]) - n[0] * n
        if np.linalg.norm(x) < 1e-9:
            raise ValueError("the rim plane is perpendicular to the left camera's x axis: the frame's x is undefined")
        return cls(c, n, x / np.linalg.norm(x), radius_mm)

    def moved(self, offset_mm: float, tilt_x_mm: float, tilt_y_mm: float) -> "MembraneFrame":
        """The plane on which deflections measured from this one read ``offset_mm + tilt_x_mm x / a
        + tilt_y_mm y / a`` (``a`` the radius): the estimator's residual frame states, applied.

        Its centre is this centre moved ``offset_mm`` along the normal, its normal this normal
        tilted by the two slopes, its ``x`` axis the spec's (the left camera's x projected)."""
        vals = np.array([offset_mm, tilt_x_mm, tilt_y_mm], dtype=np.float64)
        if not np.all(np.isfinite(vals)):
            raise ValueError(f"moving a membrane frame needs a finite offset and tilts, got {vals.tolist()}")
        a = self.radius_mm
        R = self._R
        n = R[2] - (vals[1] / a) * R[0] - (vals[2] / a) * R[1]
        return MembraneFrame.from_plane(self.center_mm + vals[0] * R[2], n, a)

    @property
    def y_axis(self) -> np.ndarray:
        return self._R[1].copy()

    def rotation(self) -> np.ndarray:
        """``R`` of shape (3, 3) with rows x, y, z: membrane = R (world - centre)."""
        return self._R.copy()

    def to_membrane(self, points_mm) -> tuple[np.ndarray, np.ndarray]:
        """World points of shape (..., 3) to membrane ``(x, y)`` (..., 2) and deflection (...,)."""
        p = (np.asarray(points_mm, dtype=np.float64) - self.center_mm) @ self._R.T
        return p[..., :2], p[..., 2]

    def to_world(self, xy, u=0.0) -> np.ndarray:
        """Membrane ``(x, y)`` of shape (..., 2) and deflection to world points (..., 3)."""
        xy = np.asarray(xy, dtype=np.float64)
        u = np.broadcast_to(np.asarray(u, dtype=np.float64), xy.shape[:-1])
        R = self._R
        return self.center_mm + xy[..., :1] * R[0] + xy[..., 1:2] * R[1] + u[..., None] * R[2]


def fit_frame_to_points(points_mm, *, radius_margin: float = DEFAULT_RADIUS_MARGIN) -> MembraneFrame:
    """A membrane frame for marker positions when no rim is known.

    The plane is the least-squares plane through the points (smallest singular vector of
    the centred points), the centre their centroid, and the radius ``radius_margin``
    times the largest in-plane distance of a point from the centre.

    Parameters
    ----------
    points_mm : ndarray of shape (M, 3)
        Marker positions (typically their mean over frames), M >= 3, not collinear.
    """
    p = np.asarray(points_mm, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 3:
        raise ValueError(f"fitting a membrane plane needs at least 3 points of shape (M, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("fitting a membrane plane: points must be finite")
    if radius_margin <= 1:
        raise ValueError(f"radius_margin must be > 1 (markers must lie inside the rim), got {radius_margin}")
    c = p.mean(axis=0)
    _, s, vt = np.linalg.svd(p - c)
    if s[1] < 1e-9 * max(s[0], 1e-300):
        raise ValueError("fitting a membrane plane: the points are collinear")
    frame = MembraneFrame.from_plane(c, vt[2], 1.0)
    xy, _ = frame.to_membrane(p)
    r = np.hypot(xy[:, 0], xy[:, 1]).max()
    return MembraneFrame(frame.center_mm, frame.normal, frame.x_axis, radius_margin * max(r, 1e-6))
