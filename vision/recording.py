"""Reading a stereo recording directory (``shared/spec/recording-format.md``, version 1).

:class:`Recording` opens a directory lazily: it reads ``recording.json``, checks that the
frame files exist (or the videos open and count ``frame_count`` frames), reads the first
frame of each camera to check their sizes, the timestamps and the calibration; frames are
decoded only when asked for. Anything that breaks the spec is a :class:`RecordingError`
naming the file and what is wrong.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .calibration import CalibrationError, StereoCalibration, load_calibration
from .formats import FormatError

__all__ = ["Recording", "RecordingError", "Truth", "load_truth", "REQUIRED_KEYS"]

REQUIRED_KEYS = ("format", "version", "fps", "frame_count", "left", "right")


class RecordingError(ValueError):
    """A recording that does not follow the spec."""


@dataclass(frozen=True, eq=False)
class Truth:
    """Ground truth of a synthetic recording (``truth.npz``); arrays as in the spec."""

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
    """Read and check ``truth.npz``."""
    path = os.fspath(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as e:
        raise FormatError(f"{path}: not a readable .npz file ({e})") from e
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


class _Source:
    """Frames of one camera: a printf pattern of image files, or a video file."""

    def __init__(self, root: Path, spec: str, side: str, n: int):
        self.root, self.spec, self.side, self.n = root, spec, side, n
        self._cap = None
        self._next = None
        if "%" in spec:
            try:
                names = [spec % k for k in (0, n - 1, n)]
            except (TypeError, ValueError):
                raise RecordingError(f"{root / 'recording.json'}: '{side}' = {spec!r} is not a valid printf pattern") from None
            missing = [k for k in range(n) if not (root / (spec % k)).is_file()]
            if missing:
                raise RecordingError(
                    f"{root}: {side} frame file {spec % missing[0]} missing "
                    f"({len(missing)} of frame_count={n} frames missing)"
                )
            if (root / names[2]).is_file():
                extra = n
                while (root / (spec % extra)).is_file():
                    extra += 1
                raise RecordingError(f"{root}: {side} has {extra} frame files but frame_count is {n}")
            self.kind = "images"
        else:
            path = root / spec
            if not path.is_file():
                raise RecordingError(f"{root}: {side} video {spec} missing")
            cap = cv2.VideoCapture(str(path))
            if not cap.isOpened():
                raise RecordingError(f"{path}: cannot be opened as a video")
            count = int(round(cap.get(cv2.CAP_PROP_FRAME_COUNT)))
            if count > 0 and count != n:
                raise RecordingError(f"{path}: video has {count} frames but frame_count is {n}")
            self._cap, self._next, self.kind = cap, 0, "video"

    def path(self, k: int) -> Path:
        return self.root / (self.spec % k) if self.kind == "images" else self.root / self.spec

    def read(self, k: int) -> np.ndarray:
        if self.kind == "images":
            file = self.path(k)
            img = cv2.imread(str(file), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise RecordingError(f"{file}: unreadable or corrupt image ({self.side} frame {k})")
        else:
            if self._next != k:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, k)
            ok, img = self._cap.read()
            self._next = k + 1 if ok else None
            if not ok:
                raise RecordingError(f"{self.path(k)}: cannot decode {self.side} frame {k}")
        if img.dtype != np.uint8 or img.ndim not in (2, 3) or img.ndim == 3 and img.shape[2] not in (3, 4):
            raise RecordingError(f"{self.path(k)}: {self.side} frame {k} is not 8-bit grayscale or BGR "
                                 f"(dtype {img.dtype}, shape {img.shape})")
        return img

    def close(self):
        if self._cap is not None:
            self._cap.release()


class Recording:
    """A stereo recording directory, opened lazily.

    Attributes
    ----------
    path : Path
    meta : dict
        ``recording.json``.
    fps : float
    n_frames : int
    t : ndarray of shape (F,)
        Frame times, s.
    image_size : (width, height)
    calibration : StereoCalibration or None
        From the calibration file when present (else compute it from ``calibration/``).
    calibration_dir : Path or None
        The chessboard pairs, when present.
    """

    def __init__(self, path):
        self.path = root = Path(path)
        meta_path = root / "recording.json"
        if not root.is_dir():
            raise RecordingError(f"{root}: not a recording directory")
        if not meta_path.is_file():
            raise RecordingError(f"{meta_path}: missing (every recording needs recording.json)")
        try:
            meta = json.loads(meta_path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise RecordingError(f"{meta_path}: not valid JSON ({e})") from None
        if not isinstance(meta, dict):
            raise RecordingError(f"{meta_path}: must hold a JSON object")
        for k in REQUIRED_KEYS:
            if k not in meta:
                raise RecordingError(f"{meta_path}: required key '{k}' missing")
        if meta["format"] != "membrane-recording":
            raise RecordingError(f"{meta_path}: unknown format {meta['format']!r} (expected 'membrane-recording')")
        if meta["version"] != 1 or isinstance(meta["version"], bool):
            raise RecordingError(f"{meta_path}: unknown version {meta['version']!r} (this reader knows version 1)")
        fps = meta["fps"]
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not np.isfinite(fps) or fps <= 0:
            raise RecordingError(f"{meta_path}: 'fps' must be a positive number, got {fps!r}")
        n = meta["frame_count"]
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise RecordingError(f"{meta_path}: 'frame_count' must be a positive integer, got {n!r}")
        for side in ("left", "right"):
            if not isinstance(meta[side], str) or not meta[side]:
                raise RecordingError(f"{meta_path}: '{side}' must be a file pattern or video name, got {meta[side]!r}")
        self.meta, self.fps, self.n_frames = meta, float(fps), n
        self.t = self._times(meta_path)
        self._left = _Source(root, meta["left"], "left", n)
        self._right = _Source(root, meta["right"], "right", n)
        left, right = self._left.read(0), self._right.read(0)
        if left.shape[:2] != right.shape[:2]:
            raise RecordingError(f"{root}: left frames are {left.shape[1]}x{left.shape[0]} px but right frames are "
                                 f"{right.shape[1]}x{right.shape[0]} px")
        self._shape = left.shape[:2]
        self.image_size = (left.shape[1], left.shape[0])
        cal_name = meta.get("calibration", "calibration.yaml")
        cal_dir = root / "calibration"
        self.calibration_dir = cal_dir if cal_dir.is_dir() else None
        self.calibration: StereoCalibration | None = None
        if (root / cal_name).is_file():
            try:
                self.calibration = load_calibration(root / cal_name)
            except CalibrationError as e:
                raise RecordingError(str(e)) from None
            if tuple(self.calibration.image_size) != self.image_size:
                raise RecordingError(f"{root / cal_name}: calibrated for {self.calibration.image_size} px, "
                                     f"but frames are {self.image_size} px")
        elif self.calibration_dir is None:
            raise RecordingError(f"{root}: neither {cal_name} nor calibration/ present")
        self.board = self._board(meta_path, meta.get("board"))
        self._truth: Truth | None = None

    def _times(self, meta_path: Path) -> np.ndarray:
        name = self.meta.get("timestamps")
        if name is None:
            return np.arange(self.n_frames) / self.fps
        file = self.path / name
        if not file.is_file():
            raise RecordingError(f"{file}: timestamps file missing")
        try:
            t = np.loadtxt(file, delimiter=",", ndmin=2, dtype=np.float64)
        except ValueError as e:
            raise RecordingError(f"{file}: not a CSV of times in seconds ({e})") from None
        if t.shape[1] != 1:
            raise RecordingError(f"{file}: expected one time per line, found {t.shape[1]} columns")
        t = t.ravel()
        if t.size != self.n_frames:
            raise RecordingError(f"{file}: {t.size} timestamps but frame_count is {self.n_frames}")
        if not np.all(np.isfinite(t)):
            raise RecordingError(f"{file}: timestamps are not all finite")
        bad = np.flatnonzero(np.diff(t) <= 0)
        if bad.size:
            k = int(bad[0])
            raise RecordingError(f"{file}: timestamps not increasing at frame {k + 1} ({t[k]} then {t[k + 1]})")
        return t

    @staticmethod
    def _board(meta_path: Path, board):
        if board is None:
            return None
        if not isinstance(board, dict) or any(k not in board for k in ("cols", "rows", "square_mm")):
            raise RecordingError(f"{meta_path}: 'board' must have 'cols', 'rows' and 'square_mm', got {board!r}")
        cols, rows, sq = board["cols"], board["rows"], board["square_mm"]
        if not (isinstance(cols, int) and isinstance(rows, int) and cols >= 2 and rows >= 2):
            raise RecordingError(f"{meta_path}: board 'cols' and 'rows' must be integers >= 2")
        if not (isinstance(sq, (int, float)) and sq > 0):
            raise RecordingError(f"{meta_path}: board 'square_mm' must be > 0")
        return {"cols": cols, "rows": rows, "square_mm": float(sq)}

    def __len__(self) -> int:
        return self.n_frames

    def frame(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``k`` of both cameras, as stored (grayscale or BGR uint8)."""
        if not 0 <= k < self.n_frames:
            raise IndexError(f"frame {k} out of range 0..{self.n_frames - 1}")
        left, right = self._left.read(k), self._right.read(k)
        for side, img in (("left", left), ("right", right)):
            if img.shape[:2] != self._shape:
                raise RecordingError(f"{(self._left if side == 'left' else self._right).path(k)}: frame {k} is "
                                     f"{img.shape[1]}x{img.shape[0]} px, the recording's frames are "
                                     f"{self.image_size[0]}x{self.image_size[1]}")
        return left, right

    def iter_gray(self, start: int = 0, stop: int | None = None, *, read_ahead: int = 8, threads: int = 2):
        """Frames ``start .. stop - 1`` as grayscale pairs, decoded ahead in worker threads.

        ``cv2.imread`` releases the GIL, so decoding overlaps with whatever the caller does
        with the previous frames (PNG decoding is the largest cost of a run).
        """
        from collections import deque
        from concurrent.futures import ThreadPoolExecutor

        stop = self.n_frames if stop is None else min(stop, self.n_frames)
        if self._left.kind == "video" or threads < 1:  # a video is read sequentially
            for k in range(start, stop):
                yield self.gray(k)
            return
        with ThreadPoolExecutor(max_workers=threads) as pool:
            pending = deque()
            nxt = start
            while nxt < stop and len(pending) < read_ahead:
                pending.append(pool.submit(self.gray, nxt))
                nxt += 1
            while pending:
                frame = pending.popleft().result()
                if nxt < stop:
                    pending.append(pool.submit(self.gray, nxt))
                    nxt += 1
                yield frame

    def gray(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``k`` of both cameras as 8-bit grayscale."""
        return tuple(img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4
                                                            else cv2.COLOR_BGR2GRAY) for img in self.frame(k))

    @property
    def truth(self) -> Truth | None:
        """``truth.npz`` when present (read on first access)."""
        if self._truth is None and (self.path / "truth.npz").is_file():
            self._truth = load_truth(self.path / "truth.npz", self.n_frames)
        return self._truth

    def calibration_pairs(self) -> list[tuple[Path, Path]]:
        """The chessboard pairs ``calibration/left_NN.png`` / ``right_NN.png``, sorted."""
        if self.calibration_dir is None:
            return []
        pairs = []
        for left in sorted(self.calibration_dir.glob("left_*.png")):
            right = left.with_name("right_" + left.name[len("left_"):])
            if not right.is_file():
                raise RecordingError(f"{left}: has no partner {right.name}")
            pairs.append((left, right))
        return pairs

    def close(self) -> None:
        self._left.close()
        self._right.close()
