"""Where a live run's frames come from, each stamped when it was captured, through a bounded queue.

- :class:`ReplayRecording`: a recording's stereo frames at its own frame times (``speed`` times
  faster); each is read and decoded before it is due and delivered when it is due, stamped with
  that instant (``t_capture_s``), as a camera delivers an image (the files' PNG decoding, 1.75 ms
  a stereo pair, is the replay's, not the frame path's);
- :class:`ReplayTracks`: a tracks file's 3-D positions, likewise;
- :class:`Cameras`: two OpenCV video sources (devices, files or stream URLs) grabbed together, or
  one side-by-side source cut in halves.

Each runs in its own thread and puts :class:`Grabbed` frames into a :class:`FrameQueue`, which holds
at most a few: when the frame path falls behind, the oldest waiting frame is dropped and counted
(no queue grows). A source that stops delivering is named once it has been silent for its
``stall_s``; it goes on when frames return, and ends after ``give_up_s`` without any::

    queue = FrameQueue(2)
    src = ReplayRecording(rec, queue, speed=1.0)
    src.start()
    frame = queue.get(timeout=1.0)          # a Grabbed, or None (nothing came), or an Ended
"""

from __future__ import annotations

import abc
import collections
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

__all__ = ["Grabbed", "Ended", "FrameQueue", "ReplayRecording", "ReplayTracks", "Cameras", "CameraFrames"]


@dataclass(frozen=True, eq=False)
class Grabbed:
    """One captured frame.

    Attributes
    ----------
    index : int
        The source's frame index (a recording's frame number; cameras: counted from 0).
    t : float
        The frame's time on the source's clock, s (a recording's ``t``; cameras: since the first).
    t_capture_s : float
        When it was captured, Unix epoch seconds (``time.time()``; a replay: when it was due).
    left, right : ndarray or None
        The gray images (recordings and cameras).
    positions_mm : ndarray of shape (n, 3) or None
        The measured 3-D positions (a tracks replay).
    """

    index: int
    t: float
    t_capture_s: float
    left: np.ndarray | None = None
    right: np.ndarray | None = None
    positions_mm: np.ndarray | None = None


@dataclass(frozen=True)
class Ended:
    """The source has ended: why (``'end of recording'``, ``'camera stopped: ...'``, an error)."""

    reason: str
    error: bool = False


class FrameQueue:
    """At most ``size`` frames waiting; a frame put into a full queue drops the oldest (counted in
    :attr:`dropped`, with their indices in :attr:`dropped_indices`, the last 10,000)."""

    def __init__(self, size: int = 2):
        if int(size) < 1:
            raise ValueError(f"the frame queue holds at least one frame, got {size!r}")
        self._q: collections.deque = collections.deque()
        self.size = int(size)
        self._cv = threading.Condition()
        self.dropped = 0
        self.dropped_indices: collections.deque = collections.deque(maxlen=10_000)
        self._ended: Ended | None = None

    def put(self, frame: Grabbed) -> None:
        with self._cv:
            if len(self._q) >= self.size:
                old = self._q.popleft()
                self.dropped += 1
                self.dropped_indices.append(old.index)
            self._q.append(frame)
            self._cv.notify()

    def end(self, ended: Ended) -> None:
        """No frame comes after those waiting: :meth:`get` returns ``ended`` once they are taken."""
        with self._cv:
            if self._ended is None:
                self._ended = ended
            self._cv.notify_all()

    def get(self, timeout: float | None = None):
        """The oldest waiting frame, else the :class:`Ended` once the source ended, else None after
        ``timeout`` s."""
        with self._cv:
            if not self._q and self._ended is None:
                self._cv.wait(timeout)
            if self._q:
                return self._q.popleft()
            return self._ended

    def __len__(self) -> int:
        with self._cv:
            return len(self._q)


class _Source(threading.Thread, metaclass=abc.ABCMeta):
    """A thread that puts frames into ``queue`` until it ends or :meth:`stop` is called."""

    def __init__(self, queue: FrameQueue, *, log=print):
        super().__init__(name=f"membrane-{type(self).__name__}", daemon=True)
        self.queue, self.log = queue, log
        self._halt = threading.Event()

    def stop(self) -> None:
        self._halt.set()

    def run(self) -> None:
        try:
            reason = self.produce()
        except BaseException as e:               # a source's failure ends the stream with its reason
            self.queue.end(Ended(f"{type(self).__name__}: {type(e).__name__}: {e}", error=True))
            return
        self.queue.end(Ended(reason))

    @abc.abstractmethod
    def produce(self) -> str:
        """Put frames into the queue until the source ends or is stopped; why it ended."""

    def _sleep_until(self, wall: float) -> bool:
        """Sleep until the ``time.monotonic()`` instant ``wall``; False where stopped first."""
        while True:
            left = wall - time.monotonic()
            if left <= 0:
                return not self._halt.is_set()
            if self._halt.wait(min(left, 0.05)):
                return False


class _Replay(_Source):
    """Frames at the source's own times ``t`` (s), ``speed`` times faster; ``start_s`` skipped."""

    def __init__(self, t: np.ndarray, queue: FrameQueue, *, speed: float = 1.0, log=print):
        super().__init__(queue, log=log)
        if not (np.isfinite(speed) and speed > 0):
            raise ValueError(f"--speed must be a positive number, got {speed!r}")
        self.t, self.speed = np.asarray(t, float), float(speed)

    def produce(self) -> str:
        t0 = float(self.t[0])
        mono0, wall0 = time.monotonic(), time.time()
        for k, tk in enumerate(self.t):
            due = (float(tk) - t0) / self.speed
            frame = self.frame(k, float(tk), wall0 + due)     # read and decoded before it is due, as a
            if not self._sleep_until(mono0 + due):           # camera delivers an image at its capture
                return "stopped"
            self.queue.put(frame)
        return "end of recording"

    @abc.abstractmethod
    def frame(self, k: int, t: float, t_capture: float) -> Grabbed:
        """Frame ``k`` (at ``t`` on the source's clock), stamped ``t_capture``."""


class ReplayRecording(_Replay):
    """A :class:`vision.recording.Recording` replayed at its frame times (see the module docstring)."""

    def __init__(self, rec, queue: FrameQueue, *, speed: float = 1.0, log=print):
        super().__init__(rec.t, queue, speed=speed, log=log)
        self.rec = rec

    def frame(self, k: int, t: float, t_capture: float) -> Grabbed:
        left, right = self.rec.gray(k)
        return Grabbed(k, t, t_capture, left=left, right=right)


class ReplayTracks(_Replay):
    """A :class:`formats.Tracks` file's positions replayed at its frame times."""

    def __init__(self, tracks, queue: FrameQueue, *, speed: float = 1.0, log=print):
        super().__init__(tracks.t, queue, speed=speed, log=log)
        self.tracks = tracks

    def frame(self, k: int, t: float, t_capture: float) -> Grabbed:
        return Grabbed(k, t, t_capture, positions_mm=np.asarray(self.tracks.position_mm[k], float))


def _open(device: str):
    dev = int(device) if str(device).isdigit() else str(device)
    cap = cv2.VideoCapture(dev)
    if not cap.isOpened():
        raise ValueError(f"the camera or stream {device!r} cannot be opened (OpenCV VideoCapture)")
    return cap


def _gray(img):
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


class Cameras(_Source):
    """Two OpenCV sources grabbed together (``left``, ``right``), or one side-by-side source
    (``right=None``: its left half the left camera's). A camera that delivers nothing for ``stall_s``
    is named (once) and reopened; after ``give_up_s`` without a frame the stream ends. Video files
    end at their end. (``opener``: what opens a source, OpenCV's ``VideoCapture`` by default.)"""

    def __init__(self, left: str, right: str | None, queue: FrameQueue, *, stall_s: float = 1.0,
                 give_up_s: float = 10.0, log=print, opener=None):
        super().__init__(queue, log=log)
        if not (stall_s > 0 and give_up_s >= stall_s):
            raise ValueError(f"need 0 < stall_s <= give_up_s, got {stall_s!r}, {give_up_s!r}")
        self.devices = (left, right)
        self.stall_s, self.give_up_s = float(stall_s), float(give_up_s)
        self._open = _open if opener is None else opener
        self.files = all(d is None or Path(str(d)).is_file() for d in self.devices)   # a file ends; a camera stalls
        self.caps = [self._open(left)] + ([] if right is None else [self._open(right)])

    def read(self):
        """One stereo pair (gray), or None where a source gave nothing."""
        if not all(c.grab() for c in self.caps):       # grab both first: the two exposures close together
            return None
        imgs = [c.retrieve()[1] for c in self.caps]
        if any(i is None for i in imgs):
            return None
        if len(imgs) == 1:                            # side by side
            w = imgs[0].shape[1] // 2
            imgs = [imgs[0][:, :w], imgs[0][:, w:2 * w]]
        return _gray(imgs[0]), _gray(imgs[1])

    def produce(self) -> str:
        k, first, last_ok, named = 0, None, time.monotonic(), False
        while not self._halt.is_set():
            pair = self.read()
            now = time.monotonic()
            if pair is None and self.files:
                return f"end of video: {self._names()}"
            if pair is None:
                silent = now - last_ok
                if silent >= self.give_up_s:
                    return f"camera stopped: no frame for {silent:.1f} s from {self._names()}"
                if silent >= self.stall_s and not named:
                    self.log(f"live: no frame for {silent:.1f} s from {self._names()}; waiting up to "
                             f"{self.give_up_s:g} s for it to return")
                    named = True
                if silent >= self.stall_s:
                    self._reopen()
                self._halt.wait(0.01)
                continue
            t_capture = time.time()
            if named:
                self.log(f"live: frames are back after {now - last_ok:.1f} s")
                named = False
            last_ok = now
            first = now if first is None else first
            self.queue.put(Grabbed(k, now - first, t_capture, left=pair[0], right=pair[1]))
            k += 1
        return "stopped"

    def _names(self) -> str:
        return " and ".join(repr(d) for d in self.devices if d is not None)

    def _reopen(self) -> None:
        for i, d in enumerate(d for d in self.devices if d is not None):
            try:
                self.caps[i].release()
                self.caps[i] = self._open(d)
            except ValueError:
                pass

    def close(self) -> None:
        for c in self.caps:
            c.release()


class CameraFrames:
    """The first frames of a camera source, as much of a :class:`vision.recording.Recording` as
    finding the rim and the markers reads (``gray``, ``n_frames``, ``t``, ``marker_diameter_mm``,
    ``meta``): a live run from cameras finds them in its first frames."""

    def __init__(self, frames: list, meta, calibration):
        if not frames:
            raise ValueError("no frame came from the cameras to find the membrane in")
        self.frames, self.meta, self.calibration = frames, meta, calibration
        self.t = np.array([f.t for f in frames])
        self.n_frames = len(frames)
        self.board = None
        self.path = "cameras"

    @property
    def marker_diameter_mm(self) -> float:
        return self.meta.marker_diameter_mm

    def gray(self, k: int):
        return self.frames[k].left, self.frames[k].right
