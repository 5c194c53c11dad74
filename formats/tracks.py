"""Tracks files (``tracks.npz``, spec version 1): 3-D marker tracks without images.

Required ``t`` (F,) and ``position_mm`` (F, M, 3) with NaN where a marker is missing;
optionally the membrane frame (all four of ``membrane_center_mm``, ``membrane_normal``,
``membrane_x_axis``, ``radius_mm``). Further arrays are kept in :attr:`Tracks.extra` and
written back unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .frame import MembraneFrame
from .npz import FormatError, check_times, read_npz, require, write_npz_atomic

__all__ = ["Tracks", "load_tracks", "save_tracks", "FRAME_KEYS", "frame_from_arrays", "frame_to_arrays"]

FRAME_KEYS = ("membrane_center_mm", "membrane_normal", "membrane_x_axis", "radius_mm")


def frame_from_arrays(path, data: dict) -> MembraneFrame | None:
    """The membrane frame stored in a file's arrays, None when it has none (all or nothing)."""
    present = [k for k in FRAME_KEYS if k in data]
    if not present:
        return None
    if len(present) != len(FRAME_KEYS):
        missing = [k for k in FRAME_KEYS if k not in data]
        raise FormatError(f"{path}: membrane frame incomplete: has {present}, lacks {missing}")
    for k, shape in zip(FRAME_KEYS, [(3,), (3,), (3,), ()]):
        if data[k].shape != shape or data[k].dtype.kind not in "fiu":
            raise FormatError(f"{path}: '{k}' has shape {data[k].shape} ({data[k].dtype}), expected {shape} numbers")
    for k in ("membrane_normal", "membrane_x_axis"):
        norm = float(np.linalg.norm(data[k]))
        if not abs(norm - 1) <= 1e-6:
            raise FormatError(f"{path}: '{k}' is not a unit vector (norm {norm:.6g})")
    try:
        return MembraneFrame(data["membrane_center_mm"], data["membrane_normal"], data["membrane_x_axis"],
                             float(data["radius_mm"]))
    except ValueError as e:
        raise FormatError(f"{path}: {e}") from e


def frame_to_arrays(frame: MembraneFrame) -> dict[str, np.ndarray]:
    return {"membrane_center_mm": frame.center_mm, "membrane_normal": frame.normal,
            "membrane_x_axis": frame.x_axis, "radius_mm": np.float64(frame.radius_mm)}


@dataclass(eq=False)
class Tracks:
    """3-D marker tracks.

    Attributes
    ----------
    t : ndarray of shape (F,)
        Frame times, s, strictly increasing.
    position_mm : ndarray of shape (F, n_markers, 3)
        Marker centres in the world frame; NaN where missing.
    frame : MembraneFrame or None
        The membrane frame, when the file has one.
    extra : dict of str to ndarray
        Any further arrays (written back unchanged by :func:`save_tracks`).
    """

    t: np.ndarray
    position_mm: np.ndarray
    frame: MembraneFrame | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return self.t.size

    @property
    def n_markers(self) -> int:
        return self.position_mm.shape[1]

    def available(self) -> np.ndarray:
        """``(F, n_markers)`` bool: the marker has a finite position in that frame."""
        return np.all(np.isfinite(self.position_mm), axis=-1)


def _check_positions(path, pos: np.ndarray, n_frames: int) -> np.ndarray:
    if pos.ndim != 3 or pos.shape[0] != n_frames or pos.shape[2] != 3:
        raise FormatError(f"{path}: 'position_mm' has shape {pos.shape}, expected (F={n_frames}, M, 3)")
    if pos.shape[1] == 0:
        raise FormatError(f"{path}: 'position_mm' has no markers")
    pos = pos.astype(np.float64)
    if np.isinf(pos).any():
        raise FormatError(f"{path}: 'position_mm' has infinite values (missing must be NaN)")
    return pos


def load_tracks(path) -> Tracks:
    """Read and check a tracks file; a :class:`FormatError` names the file and what is wrong."""
    data = read_npz(path)
    if "position_mm" not in data and "prior_mm" in data:
        raise FormatError(f"{path}: a results file (it has 'prior_mm'), not a tracks file ('position_mm'): this command "
                          "reads tracks or a recording")
    t = check_times(path, require(path, data, "t", 1))
    pos = _check_positions(path, require(path, data, "position_mm", 3), t.size)
    frame = frame_from_arrays(path, data)
    extra = {k: v for k, v in data.items() if k not in ("t", "position_mm", *FRAME_KEYS)}
    return Tracks(t, pos, frame, extra)


def save_tracks(path, tracks: Tracks) -> None:
    """Write a tracks file atomically (checked as the reader checks it)."""
    t = check_times(path, np.asarray(tracks.t))
    pos = _check_positions(path, np.asarray(tracks.position_mm), t.size)
    arrays = {**tracks.extra, "t": t, "position_mm": pos}
    if tracks.frame is not None:
        arrays.update(frame_to_arrays(tracks.frame))
    write_npz_atomic(path, arrays)
