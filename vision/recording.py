"""Reading a stereo recording directory (``shared/spec/recording-format.md``, version 1).

:class:`Recording` opens a directory lazily: it reads ``recording.json`` (checked by
:func:`formats.read_recording_meta`), checks that the frame files exist (or the videos open
and count ``frame_count`` frames), reads the first frame of each camera to check their
sizes, the timestamps and the calibration; frames are decoded only when asked for.
Anything that breaks the spec is a :class:`formats.RecordingError` naming the file and
what is wrong.
"""

from __future__ import annotations

from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from formats import RecordingError, RecordingMeta, Truth, load_truth, read_recording_meta, read_timestamps
from formats.calibration import CalibrationError, StereoCalibration, load_calibration
from formats.recording import inside

from .png import read_gray8

__all__ = ["Recording"]


class _Source:
    """Frames of one camera: a printf pattern of image files, or a video file."""

    def __init__(self, root: Path, spec: str, side: str, n: int):
        self.root, self.spec, self.side, self.n = root, spec, side, n
        self._cap = None
        self._next = None
        if "%" in spec:
            try:
                spec % 0
            except (TypeError, ValueError):
                raise RecordingError(f"{root / 'recording.json'}: '{side}' = {spec!r} is not a valid printf pattern") from None
            # the frames present, counted up from 0 (the cost is the frames there, not the count declared),
            # each inside the recording's folder after its symlinks
            present = 0
            while present <= n and inside(root, spec % present, side, spec).is_file():
                present += 1
            if present < n:
                raise RecordingError(f"{root}: {side} frame file {spec % present} missing (frame_count is {n}; "
                                     f"{present} frame files before it)")
            if present > n:
                extra = n
                while inside(root, spec % extra, side, spec).is_file():
                    extra += 1
                raise RecordingError(f"{root}: {side} has {extra} frame files but frame_count is {n}")
            self.kind = "images"
        else:
            path = inside(root, spec, side)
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
            img = None
            if file.suffix.lower() == ".png":             # 8-bit grayscale PNG: the fast path
                try:
                    img = read_gray8(file)
                except OSError:
                    img = None                            # cv2 reports it below
            if img is None:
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
    meta : formats.RecordingMeta
        ``recording.json``, checked (hints included).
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

    def __init__(self, path, *, read_calibration: bool = True):
        self.path = root = Path(path)
        self.meta: RecordingMeta = read_recording_meta(root)
        self.fps, self.n_frames = self.meta.fps, self.meta.frame_count
        n = self.n_frames
        self.t = read_timestamps(self.meta)
        self._left = _Source(root, self.meta.left, "left", n)
        self._right = _Source(root, self.meta.right, "right", n)
        left, right = self._left.read(0), self._right.read(0)
        if left.shape[:2] != right.shape[:2]:
            raise RecordingError(f"{root}: left frames are {left.shape[1]}x{left.shape[0]} px but right frames are "
                                 f"{right.shape[1]}x{right.shape[0]} px")
        self._shape = left.shape[:2]
        self.image_size = (left.shape[1], left.shape[0])
        cal_name = self.meta.calibration
        cal_file = inside(root, cal_name, "calibration")
        cal_dir = inside(root, "calibration", None)
        self.calibration_dir = cal_dir if cal_dir.is_dir() else None
        self.calibration: StereoCalibration | None = None
        if cal_file.is_file() and read_calibration:
            try:
                self.calibration = load_calibration(cal_file)
            except CalibrationError as e:
                raise RecordingError(str(e)) from None
            if tuple(self.calibration.image_size) != self.image_size:
                raise RecordingError(f"{root / cal_name}: calibrated for {self.calibration.image_size} px, "
                                     f"but frames are {self.image_size} px")
        elif self.calibration_dir is None:
            if cal_file.is_file():               # (not read: the chessboard pairs were asked for)
                raise RecordingError(f"{root}: no calibration/ folder of chessboard pairs to calibrate from "
                                     f"({cal_name} is there: it is what a calibration writes)")
            raise RecordingError(f"{root}: neither {cal_name} nor calibration/ present")
        self.board = self.meta.board
        self._truth: Truth | None = None

    @property
    def marker_diameter_mm(self) -> float:
        """The markers' diameter: the recording's hint, else the default 5 mm."""
        return self.meta.marker_diameter_mm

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

        The decoders (:mod:`vision.png`'s zlib and compiled pass, ``cv2.imread``) release the
        GIL, so decoding overlaps with whatever the caller does with the previous frames (PNG
        decoding is the largest cost of a run after the tracking).
        """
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
        if self._truth is None and inside(self.path, "truth.npz", None).is_file():
            self._truth = load_truth(self.path / "truth.npz", self.n_frames)
        return self._truth

    def calibration_pairs(self) -> list[tuple[Path, Path]]:
        """The chessboard pairs ``calibration/left_NN.png`` / ``right_NN.png``, sorted."""
        if self.calibration_dir is None:
            return []
        pairs = []
        for left in sorted(self.calibration_dir.glob("left_*.png")):
            right = left.with_name("right_" + left.name[len("left_"):])
            for p in (left, right):
                inside(self.path, str(p.relative_to(self.path)), None)
            if not right.is_file():
                raise RecordingError(f"{left}: has no partner {right.name}")
            pairs.append((left, right))
        return pairs

    def close(self) -> None:
        self._left.close()
        self._right.close()
