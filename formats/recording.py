"""The recording directory's own files (spec version 1): ``recording.json``, timestamps, ``truth.npz``.

:func:`read_recording_meta` checks ``recording.json`` key by key and returns a
:class:`RecordingMeta`; :func:`read_timestamps` reads the optional timestamps CSV;
:func:`load_truth` reads the optional ground truth. The frames themselves and
``calibration.yaml`` need OpenCV and are read by :class:`vision.recording.Recording`.

The optional hints of ``recording.json`` are decided here, once: ``membrane.radius_mm``,
``membrane.marker_diameter_mm`` (default :data:`DEFAULT_MARKER_DIAMETER_MM`, the paper's
5 mm markers), ``membrane.surface`` (``"markers"``, the default, or ``"texture"``), ``points_xy_mm``
(points of interest, membrane coordinates) and ``excitation_hz``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .npz import FormatError, read_npz

__all__ = ["inside", "RecordingError", "RecordingMeta", "read_recording_meta", "read_timestamps", "Truth", "load_truth",
           "REQUIRED_KEYS", "DEFAULT_MARKER_DIAMETER_MM", "SURFACES", "check_points_xy"]

#: The most frames a recording may declare.
MAX_FRAMES = 10_000_000
REQUIRED_KEYS = ("format", "version", "fps", "frame_count", "left", "right")
#: Marker diameter when ``recording.json`` gives none (the paper's markers).
DEFAULT_MARKER_DIAMETER_MM = 5.0
#: What ``membrane.surface`` may say: dark glued markers (the default) or the surface's own texture.
SURFACES = ("markers", "texture")
#: The most points of interest a recording (or ``--points-xy``) may name.
MAX_POINTS = 10_000


class RecordingError(FormatError):
    """A recording that does not follow the spec."""


def _positive_number(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) and v > 0


@dataclass(frozen=True)
class RecordingMeta:
    """``recording.json``, checked.

    Attributes
    ----------
    path : Path
        The recording directory.
    fps : float
    frame_count : int
    left, right : str
        printf pattern of the frame files, or a video file name, relative to ``path``.
    timestamps : str or None
        Timestamps CSV file name (None: ``k / fps``).
    calibration : str
        Calibration file name (default ``calibration.yaml``).
    board : dict or None
        ``{"cols", "rows", "square_mm"}`` of the chessboard in ``calibration/``.
    radius_mm, marker_diameter_mm, excitation_hz : float or None
        The optional hints (``marker_diameter_mm`` falls back to the default).
    surface : {"markers", "texture"}
        ``membrane.surface`` (default "markers").
    points_xy_mm : ndarray of shape (P, 2) or None
        The points of interest (membrane coordinates, mm), in the given order.
    description : str
    raw : dict
        The whole JSON object (extra keys included).
    """

    path: Path
    fps: float
    frame_count: int
    left: str
    right: str
    timestamps: str | None
    calibration: str
    board: dict | None
    radius_mm: float | None
    marker_diameter_mm: float
    excitation_hz: float | None
    surface: str = "markers"
    points_xy_mm: np.ndarray | None = None
    description: str = ""
    raw: dict = field(default_factory=dict)


def inside(root: Path, rel: str, key: str | None, given: str | None = None) -> Path:
    """``root / rel``, where ``rel`` is a path of ``recording.json``'s key ``key``: relative to the
    recording's folder (the spec) and, after symlinks, inside it. A :class:`RecordingError` names the
    key and the path otherwise: a recording from elsewhere must not make the program read the user's
    other files. ``given`` is the value as written where ``rel`` is made from it (a frame of a pattern);
    ``key`` None: a file the spec names itself (``truth.npz``, ``calibration/``), held to the same rule."""
    where = (f"{root / 'recording.json'}: '{key}' = {(rel if given is None else given)!r}" if key is not None
             else f"{root / rel}")
    p = Path(rel)
    if p.is_absolute():
        raise RecordingError(f"{where} is an absolute path; every path in recording.json is relative to the "
                             "recording's folder and must lie inside it")
    target = root / p
    real_root, real = os.path.realpath(root), os.path.realpath(target)
    if os.path.commonpath([real_root, real]) != real_root:
        raise RecordingError(f"{where} resolves to {real}, outside the recording's folder {real_root}; every path in "
                             "recording.json must lie inside it")
    return target


def check_points_xy(value, where: str, radius_mm: float | None = None) -> np.ndarray:
    """Points of interest ``[[x, y], ...]`` (mm, membrane coordinates) as a (P, 2) float array; a
    :class:`RecordingError` says what is wrong, prefixed by ``where`` (the file and key, or the option).
    With ``radius_mm``, every point must lie on the membrane (within its radius)."""
    rows = value if isinstance(value, (list, tuple)) else None
    if rows is None or not rows or len(rows) > MAX_POINTS or not all(
            isinstance(r, (list, tuple)) and len(r) == 2 and all(_finite_number(v) for v in r) for r in rows):
        raise RecordingError(f"{where} must be a non-empty list (at most {MAX_POINTS}) of [x, y] pairs of finite "
                             f"numbers in mm, got {_short(value)}")
    a = np.array(rows, float).reshape(-1, 2)
    if radius_mm is not None:
        r = np.hypot(a[:, 0], a[:, 1])
        far = np.flatnonzero(r > radius_mm)
        if far.size:
            i = int(far[0])
            raise RecordingError(f"{where}: point {i} ({a[i, 0]:g}, {a[i, 1]:g}) mm lies {r[i]:.4g} mm from the "
                                 f"centre, beyond the membrane's radius {radius_mm:g} mm ({far.size} such points)")
    return a


def _finite_number(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)


def _short(v) -> str:
    text = repr(v)
    return text if len(text) <= 80 else text[:77] + "..."


def read_recording_meta(root) -> RecordingMeta:
    """Read and check ``root/recording.json``; a :class:`RecordingError` names the key and the problem."""
    root = Path(root)
    meta_path = root / "recording.json"
    if not root.is_dir():
        raise RecordingError(f"{root}: not a recording directory")
    if not meta_path.is_file():
        raise RecordingError(f"{meta_path}: missing (every recording needs recording.json)")
    try:
        meta = json.loads(meta_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RecordingError(f"{meta_path}: not valid JSON ({e})") from None
    except RecursionError:
        raise RecordingError(f"{meta_path}: nested too deeply to be a recording.json") from None
    if not isinstance(meta, dict):
        raise RecordingError(f"{meta_path}: must hold a JSON object")
    for k in REQUIRED_KEYS:
        if k not in meta:
            raise RecordingError(f"{meta_path}: required key '{k}' missing")
    if meta["format"] != "membrane-recording":
        raise RecordingError(f"{meta_path}: unknown format {meta['format']!r} (expected 'membrane-recording')")
    if meta["version"] != 1 or isinstance(meta["version"], bool):
        raise RecordingError(f"{meta_path}: unknown version {meta['version']!r} (this reader knows version 1)")
    if not _positive_number(meta["fps"]):
        raise RecordingError(f"{meta_path}: 'fps' must be a positive number, got {meta['fps']!r}")
    n = meta["frame_count"]
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise RecordingError(f"{meta_path}: 'frame_count' must be a positive integer, got {n!r}")
    if n > MAX_FRAMES:
        raise RecordingError(f"{meta_path}: 'frame_count' {n} is beyond {MAX_FRAMES} frames (about 38 h at 72 fps); "
                             "a frame's arrays alone would exhaust memory")
    for side in ("left", "right"):
        if not isinstance(meta[side], str) or not meta[side]:
            raise RecordingError(f"{meta_path}: '{side}' must be a file pattern or video name, got {meta[side]!r}")
        try:
            first = meta[side] % 0 if "%" in meta[side] else meta[side]
        except (TypeError, ValueError):
            raise RecordingError(f"{meta_path}: '{side}' = {meta[side]!r} is not a valid printf pattern") from None
        inside(root, first, side, meta[side])
    ts = meta.get("timestamps")
    if ts is not None and (not isinstance(ts, str) or not ts):
        raise RecordingError(f"{meta_path}: 'timestamps' must be a CSV file name or null, got {ts!r}")
    if ts is not None:
        inside(root, ts, "timestamps")
    cal = meta.get("calibration", "calibration.yaml")
    if not isinstance(cal, str) or not cal:
        raise RecordingError(f"{meta_path}: 'calibration' must be a file name, got {cal!r}")
    inside(root, cal, "calibration")
    membrane = meta.get("membrane") or {}
    if not isinstance(membrane, dict):
        raise RecordingError(f"{meta_path}: 'membrane' must be an object of hints, got {membrane!r}")
    for k in ("radius_mm", "marker_diameter_mm"):
        if k in membrane and not _positive_number(membrane[k]):
            raise RecordingError(f"{meta_path}: membrane '{k}' must be a positive number, got {membrane[k]!r}")
    surface = membrane.get("surface", "markers")
    if surface not in SURFACES:
        raise RecordingError(f"{meta_path}: membrane 'surface' must be 'markers' or 'texture', got {_short(surface)}")
    points = meta.get("points_xy_mm")
    if points is not None:
        points = check_points_xy(points, f"{meta_path}: 'points_xy_mm'",
                                 float(membrane["radius_mm"]) if "radius_mm" in membrane else None)
    hz = meta.get("excitation_hz")
    if hz is not None and not _positive_number(hz):
        raise RecordingError(f"{meta_path}: 'excitation_hz' must be a positive number, got {hz!r}")
    if hz is not None and not hz < 0.5 * float(meta["fps"]):
        raise RecordingError(f"{meta_path}: 'excitation_hz' = {hz:g} Hz is at or above half the frame rate "
                             f"({0.5 * float(meta['fps']):g} Hz): frames at {float(meta['fps']):g} fps cannot show it")
    desc = meta.get("description", "")
    return RecordingMeta(
        path=root, fps=float(meta["fps"]), frame_count=n, left=meta["left"], right=meta["right"], timestamps=ts,
        calibration=cal, board=_board(meta_path, meta.get("board")),
        radius_mm=float(membrane["radius_mm"]) if "radius_mm" in membrane else None,
        marker_diameter_mm=float(membrane.get("marker_diameter_mm", DEFAULT_MARKER_DIAMETER_MM)),
        excitation_hz=None if hz is None else float(hz), surface=surface, points_xy_mm=points, description=desc if isinstance(desc, str) else str(desc),
        raw=meta,
    )


def _board(meta_path: Path, board):
    if board is None:
        return None
    if not isinstance(board, dict) or any(k not in board for k in ("cols", "rows", "square_mm")):
        raise RecordingError(f"{meta_path}: 'board' must have 'cols', 'rows' and 'square_mm', got {board!r}")
    cols, rows, sq = board["cols"], board["rows"], board["square_mm"]
    if not (isinstance(cols, int) and isinstance(rows, int) and not isinstance(cols, bool)
            and not isinstance(rows, bool) and cols >= 2 and rows >= 2):
        raise RecordingError(f"{meta_path}: board 'cols' and 'rows' must be integers >= 2")
    if not _positive_number(sq):
        raise RecordingError(f"{meta_path}: board 'square_mm' must be > 0")
    return {"cols": cols, "rows": rows, "square_mm": float(sq)}


def read_timestamps(meta: RecordingMeta) -> np.ndarray:
    """Frame times, s: the timestamps CSV (one time per line) or ``k / fps``."""
    if meta.timestamps is None:
        return np.arange(meta.frame_count) / meta.fps
    file = inside(meta.path, meta.timestamps, "timestamps")
    if not file.is_file():
        raise RecordingError(f"{file}: timestamps file missing")
    try:
        t = np.loadtxt(file, delimiter=",", ndmin=2, dtype=np.float64)
    except ValueError as e:
        raise RecordingError(f"{file}: not a CSV of times in seconds ({e})") from None
    if t.shape[1] != 1:
        raise RecordingError(f"{file}: expected one time per line, found {t.shape[1]} columns")
    t = t.ravel()
    if t.size != meta.frame_count:
        raise RecordingError(f"{file}: {t.size} timestamps but frame_count is {meta.frame_count}")
    if not np.all(np.isfinite(t)):
        raise RecordingError(f"{file}: timestamps are not all finite")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        k = int(bad[0])
        raise RecordingError(f"{file}: timestamps not increasing at frame {k + 1} ({t[k]} then {t[k + 1]})")
    if t.size > 1:
        step = float(np.median(np.diff(t)))
        ratio = step * meta.fps
        if not 0.1 <= ratio <= 10:
            hint = " (milliseconds? the spec's timestamps are seconds)" if 300 <= ratio <= 3000 else ""
            raise RecordingError(f"{file}: the median time step is {step:g} s but fps is {meta.fps:g} "
                                 f"(a step of {1 / meta.fps:g} s){hint}")
    return t


@dataclass(frozen=True, eq=False)
class Truth:
    """Ground truth of a synthetic recording (``truth.npz``); arrays as in the spec.

    Attributes
    ----------
    t : ndarray of shape (F,)
    radius_mm : float
    membrane_center_mm, membrane_normal, membrane_x_axis : ndarray of shape (3,)
    marker_xy_mm : ndarray of shape (n_markers, 2)
    position_mm : ndarray of shape (F, n_markers, 3)
    deflection_mm : ndarray of shape (F, n_markers)
    visible_left, visible_right : ndarray of bool, shape (F, n_markers)
    extra : dict of str to ndarray
    """

    t: np.ndarray
    radius_mm: float
    membrane_center_mm: np.ndarray
    membrane_normal: np.ndarray
    membrane_x_axis: np.ndarray
    marker_xy_mm: np.ndarray
    position_mm: np.ndarray
    deflection_mm: np.ndarray
    visible_left: np.ndarray
    visible_right: np.ndarray
    extra: dict

    @property
    def n_markers(self) -> int:
        return self.marker_xy_mm.shape[0]


_TRUTH_SHAPES = {"t": ("F",), "radius_mm": (), "membrane_center_mm": (3,), "membrane_normal": (3,),
                 "membrane_x_axis": (3,), "marker_xy_mm": ("M", 2), "position_mm": ("F", "M", 3),
                 "deflection_mm": ("F", "M"), "visible_left": ("F", "M"), "visible_right": ("F", "M")}


def load_truth(path, n_frames: int | None = None) -> Truth:
    """Read and check ``truth.npz`` (``n_frames``: the recording's frame count, when known)."""
    path = os.fspath(path)
    data = read_npz(path)
    dims = {} if n_frames is None else {"F": n_frames}
    for k, shape in _TRUTH_SHAPES.items():
        if k not in data:
            raise FormatError(f"{path}: required array '{k}' missing")
        a = data[k]
        if a.ndim != len(shape):
            raise FormatError(f"{path}: '{k}' has shape {a.shape}, expected {shape}")
        for n, s in zip(a.shape, shape):
            if isinstance(s, int) and n != s or isinstance(s, str) and dims.setdefault(s, n) != n:
                raise FormatError(f"{path}: '{k}' has shape {a.shape}, inconsistent with {shape} ({dims})")
    extra = {k: v for k, v in data.items() if k not in _TRUTH_SHAPES}
    return Truth(**{k: data[k] for k in _TRUTH_SHAPES if k != "radius_mm"}, radius_mm=float(data["radius_mm"]),
                 extra=extra)
