"""The one progress report of every command: ``progress(done, total)`` callables.

On a terminal, a tqdm bar (tqdm comes with viser; the field's progress bar, not a hand-written
one). Into a log (stderr not a terminal), no carriage returns: a plain line at the start, at
most one every 10 s, and one at the end.
"""

from __future__ import annotations

import sys
import time

from tqdm import tqdm

__all__ = ["Progress", "LOG_EVERY_S"]

#: Seconds between the lines written into a log.
LOG_EVERY_S = 10.0


class Progress:
    """A progress callable ``(done, total)`` labelled ``label``, writing to ``stream`` (stderr).

    ``terminal`` forces the bar (True) or the log lines (False); by default the stream decides.
    """

    def __init__(self, label: str, *, stream=None, terminal: bool | None = None):
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        isatty = getattr(self.stream, "isatty", None)
        self.terminal = bool(isatty and isatty()) if terminal is None else bool(terminal)
        self.t0 = time.perf_counter()
        self._last = -float("inf")
        self._bar = None
        self._ended = False

    def __call__(self, done: int, total: int) -> None:
        done, total = int(done), max(int(total), 1)
        if self.terminal:
            self._tick_bar(done, total)
        else:
            self._tick_log(done, total)

    def _tick_bar(self, done: int, total: int) -> None:
        if self._bar is None:
            self._bar = tqdm(total=total, desc=f"{self.label:8s}", file=self.stream, leave=True, mininterval=0.2,
                             unit="")
        if self._bar.total != total:
            self._bar.total = total
        self._bar.update(done - self._bar.n)
        if done >= total:
            self._bar.close()

    def _tick_log(self, done: int, total: int) -> None:
        now = time.perf_counter()
        end = done >= total
        if end and self._ended:
            return
        if not end and now - self._last < LOG_EVERY_S:
            return
        self._last = now
        self._ended = end
        self.stream.write(f"{self.label:8s} {100 * done / total:5.1f}% ({done}/{total}) {now - self.t0:6.1f} s\n")
        self.stream.flush()
