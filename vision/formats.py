"""Tracks and results files (``shared/spec/recording-format.md``, version 1).

Readers check every required array, its shape and type, and refuse what breaks the
contract with a :class:`FormatError` naming the file and the array; extra arrays are
ignored. Writers check what they write the same way.
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass, field

import numpy as np

from .geometry import MembraneFrame

__all__ = ["FormatError", "Tracks", "Results", "load_tracks", "save_tracks", "load_results", "save_results"]

FRAME_KEYS = ("membrane_center_mm", "membrane_normal", "membrane_x_axis", "radius_mm")


class FormatError(ValueError):
    """A file that does not follow the recording/tracks/results format."""


def _open_npz(path) -> dict[str, np.ndarray]:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FormatError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise FormatError(f"{path}: not a readable .npz file ({e})") from e


def _need(path, data: dict, key: str, ndim: int, dtype_kind: str = "fiu") -> np.ndarray:
    if key not in data:
        raise FormatError(f"{path}: required array '{key}' missing")
    a = data[key]
    if a.ndim != ndim:
        raise FormatError(f"{path}: '{key}' has shape {a.shape}, expected {ndim} dimensions")
    if a.dtype.kind not in dtype_kind:
        raise FormatError(f"{path}: '{key}' has dtype {a.dtype}, expected a numeric array")
    return a


def _check_times(path, t: np.ndarray) -> np.ndarray:
    t = t.astype(np.float64)
    if t.size == 0:
        raise FormatError(f"{path}: 't' is empty")
    if not np.all(np.isfinite(t)):
        raise FormatError(f"{path}: 't' has non-finite values")
    if t.size > 1 and not np.all(np.diff(t) > 0):
        k = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise FormatError(f"{path}: 't' is not strictly increasing (t[{k}]={t[k]}, t[{k + 1}]={t[k + 1]})")
    return t


def _frame_from(path, data: dict) -> MembraneFrame | None:
    present = [k for k in FRAME_KEYS if k in data]
    if not present:
        return None
    if len(present) != len(FRAME_KEYS):
        missing = [k for k in FRAME_KEYS if k not in data]
        raise FormatError(f"{path}: membrane frame incomplete: has {present}, lacks {missing}")
    for k, shape in zip(FRAME_KEYS, [(3,), (3,), (3,), ()]):
        if data[k].shape != shape:
            raise FormatError(f"{path}: '{k}' has shape {data[k].shape}, expected {shape}")
    for k in ("membrane_normal", "membrane_x_axis"):
        if abs(np.linalg.norm(data[k]) - 1) > 1e-6:
            raise FormatError(f"{path}: '{k}' is not a unit vector (norm {np.linalg.norm(data[k]):.6g})")
    try:
        return MembraneFrame(data["membrane_center_mm"], data["membrane_normal"], data["membrane_x_axis"],
                             float(data["radius_mm"]))
    except ValueError as e:
        raise FormatError(f"{path}: {e}") from e


def _frame_arrays(frame: MembraneFrame) -> dict[str, np.ndarray]:
    return {"membrane_center_mm": frame.center_mm, "membrane_normal": frame.normal,
            "membrane_x_axis": frame.x_axis, "radius_mm": np.float64(frame.radius_mm)}


@dataclass(eq=False)
class Tracks:
    """3-D marker tracks.

    Attributes
    ----------
    t : ndarray of shape (F,)
        Frame times, s, strictly increasing.
    position_mm : ndarray of shape (F, M, 3)
        Marker centres in the world frame; NaN where missing.
    frame : MembraneFrame or None
        The membrane frame, when the file has one.
    extra : dict
        Any further arrays (written back unchanged by :func:`save_tracks`).
    """

    t: np.ndarray
    position_mm: np.ndarray
    frame: MembraneFrame | None = None
    extra: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return self.t.size

    @property
    def n_markers(self) -> int:
        return self.position_mm.shape[1]

    def available(self) -> np.ndarray:
        """``(F, M)`` bool: the marker has a finite position in that frame."""
        return np.all(np.isfinite(self.position_mm), axis=-1)


def load_tracks(path) -> Tracks:
    data = _open_npz(path)
    t = _check_times(path, _need(path, data, "t", 1))
    pos = _need(path, data, "position_mm", 3).astype(np.float64)
    if pos.shape[0] != t.size or pos.shape[2] != 3:
        raise FormatError(f"{path}: 'position_mm' has shape {pos.shape}, expected (F={t.size}, M, 3)")
    if pos.shape[1] == 0:
        raise FormatError(f"{path}: 'position_mm' has no markers")
    if np.isinf(pos).any():
        raise FormatError(f"{path}: 'position_mm' has infinite values (missing must be NaN)")
    frame = _frame_from(path, data)
    extra = {k: v for k, v in data.items() if k not in ("t", "position_mm", *FRAME_KEYS)}
    return Tracks(t, pos, frame, extra)


def save_tracks(path, tracks: Tracks) -> None:
    t = _check_times(path, np.asarray(tracks.t))
    pos = np.asarray(tracks.position_mm, dtype=np.float64)
    if pos.ndim != 3 or pos.shape[0] != t.size or pos.shape[2] != 3:
        raise FormatError(f"{path}: position_mm has shape {pos.shape}, expected (F={t.size}, M, 3)")
    arrays = {**tracks.extra, "t": t, "position_mm": pos}
    if tracks.frame is not None:
        arrays.update(_frame_arrays(tracks.frame))
    np.savez_compressed(path, **arrays)


RESULT_SHAPES = {
    "marker_xy_mm": ("M", 2), "marker_rest_mm": ("M", 3), "is_measurement": ("M",),
    "measured_mm": ("F", "M"), "prior_mm": ("F", "M"), "posterior_mm": ("F", "M"), "prior_std_mm": ("F", "M"),
    "horizons_s": ("H",), "ahead_mm": ("H", "F", "M"),
}


@dataclass(eq=False)
class Results:
    """What a run of the estimator writes (all arrays of the spec, plus extras).

    Attributes
    ----------
    t : ndarray of shape (F,)
    frame : MembraneFrame
    marker_xy_mm : ndarray of shape (M, 2)
    marker_rest_mm : ndarray of shape (M, 3)
    is_measurement : ndarray of bool, shape (M,)
    measured_mm, prior_mm, posterior_mm, prior_std_mm : ndarray of shape (F, M)
    horizons_s : ndarray of shape (H,)
    ahead_mm : ndarray of shape (H, F, M)
    extra : dict
        Further arrays, e.g. ``posterior_std_mm``, ``used``, ``rejected``, ``log_likelihood``.
    """

    t: np.ndarray
    frame: MembraneFrame
    marker_xy_mm: np.ndarray
    marker_rest_mm: np.ndarray
    is_measurement: np.ndarray
    measured_mm: np.ndarray
    prior_mm: np.ndarray
    posterior_mm: np.ndarray
    prior_std_mm: np.ndarray
    horizons_s: np.ndarray
    ahead_mm: np.ndarray
    extra: dict = field(default_factory=dict)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {**self.extra, "t": self.t, **_frame_arrays(self.frame)}
        for k in RESULT_SHAPES:
            out[k] = getattr(self, k)
        out["is_measurement"] = np.asarray(self.is_measurement, dtype=bool)
        return out


def _check_result_shapes(path, arrays: dict) -> None:
    dims = {"F": arrays["t"].size}
    for k, shape in RESULT_SHAPES.items():
        a = np.asarray(arrays[k])
        if a.ndim != len(shape):
            raise FormatError(f"{path}: '{k}' has shape {a.shape}, expected {shape}")
        for n, s in zip(a.shape, shape):
            if isinstance(s, int) and n != s or isinstance(s, str) and dims.setdefault(s, n) != n:
                raise FormatError(f"{path}: '{k}' has shape {a.shape}, inconsistent with {shape} (F, M, H = {dims})")


def save_results(path, results: Results) -> None:
    arrays = results.arrays()
    _check_times(path, np.asarray(arrays["t"]))
    _check_result_shapes(path, arrays)
    np.savez_compressed(path, **arrays)


def load_results(path) -> Results:
    data = _open_npz(path)
    t = _check_times(path, _need(path, data, "t", 1))
    frame = _frame_from(path, data)
    if frame is None:
        raise FormatError(f"{path}: required membrane frame arrays {list(FRAME_KEYS)} missing")
    for k, shape in RESULT_SHAPES.items():
        _need(path, data, k, len(shape), "fiub")
    if data["is_measurement"].dtype != bool:
        raise FormatError(f"{path}: 'is_measurement' must be bool, got {data['is_measurement'].dtype}")
    _check_result_shapes(path, data)
    known = {"t", *FRAME_KEYS, *RESULT_SHAPES}
    return Results(t=t, frame=frame, **{k: data[k] for k in RESULT_SHAPES},
                   extra={k: v for k, v in data.items() if k not in known})
