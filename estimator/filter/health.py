"""The filter's health monitor: is the run still consistent with its model?

Watched per frame, from what the filter computes anyway:

- the normalised innovation squared per measurement (NIS / m: 1 on average for a consistent
  filter), as a running mean over ``WINDOW_S`` seconds; above ``NIS_LIMIT`` the innovations
  are about ``sqrt(NIS_LIMIT)`` = 5 times larger than the model expects;
- the state and covariance being finite;
- the deflection staying below ``DIVERGED_MM`` (a membrane does not move a metre: the setpoint
  method's runaway reaches 10^6 mm).

A frame is *diverged* when any of these fails. What then happens is the config's
``on_divergence``: ``warn`` (record, report), ``reset`` (re-initialise the filter there, as
after a long pause) or ``stop`` (an error naming the frame and the reason).
"""

from __future__ import annotations

import numpy as np

__all__ = ["NIS_LIMIT", "WINDOW_S", "DIVERGED_MM", "OK", "WARNED", "RESET", "HealthMonitor", "Diverged", "act_on_divergence"]

NIS_LIMIT = 25.0
WINDOW_S = 1.0
DIVERGED_MM = 1000.0
#: Chunks longer than this are checked at once (:meth:`HealthMonitor.check_frames`).
VECTORISE_FRAMES = 24
#: Health codes per frame (the results' ``health``).
OK, WARNED, RESET = 0, 1, 2


class Diverged(ValueError):
    """The run stopped by ``on_divergence='stop'``."""


class HealthMonitor:
    """Running checks over the frames of a run (see the module docstring).

    ``check(k, t, nis, m, posterior_max_abs, finite)`` returns None or the reason frame ``k``
    is diverged; :attr:`codes` (F,) and :attr:`events` (frame, time, reason) record it.
    """

    def __init__(self, n_frames: int):
        self.codes = np.zeros(n_frames, np.int8)
        self.events: list[tuple[int, float, str]] = []
        self._hist: list[tuple[float, float, int]] = []     # (t, nis, m) within the window
        self._sum = np.zeros(2)
        self._bad = False

    def ensure(self, k: int) -> None:
        """Room in :attr:`codes` for frame ``k`` (a live run does not know its length: it doubles)."""
        if k >= self.codes.size:
            self.codes = np.concatenate([self.codes, np.zeros(max(k + 1, 2 * self.codes.size) - self.codes.size,
                                                              np.int8)])

    def restart(self) -> None:
        """After a re-initialisation: the window starts empty."""
        self._hist.clear()
        self._sum[:] = 0.0
        self._bad = False

    def check(self, k: int, t: float, nis: float, m: int, posterior_max_abs: float, finite: bool) -> str | None:
        if not finite:
            return self._flag(k, t, "the state or its covariance is not finite")
        if posterior_max_abs > DIVERGED_MM:
            return self._flag(k, t, f"the estimated deflection reaches {posterior_max_abs:.3g} mm")
        if m > 0 and np.isfinite(nis):
            self._hist.append((t, nis, m))
            self._sum += (nis, m)
        while self._hist and self._hist[0][0] < t - WINDOW_S:
            _, n0, m0 = self._hist.pop(0)
            self._sum -= (n0, m0)
        if self._sum[1] >= 10 and self._hist[-1][0] - self._hist[0][0] >= 0.5 * WINDOW_S:
            r = self._sum[0] / self._sum[1]
            if r > NIS_LIMIT:
                return self._flag(k, t, f"the innovations are {np.sqrt(r):.0f} times larger than the model "
                                        f"expects over {WINDOW_S:g} s (NIS per measurement {r:.3g})")
        self._bad = False
        return None

    def check_frames(self, k0: int, t: np.ndarray, nis: np.ndarray, m: np.ndarray, posterior_max_abs: np.ndarray,
                     finite: np.ndarray) -> tuple[int, str] | None:
        """:meth:`check` of frames ``k0, k0 + 1, ...`` (arrays of one value per frame), with the
        same result: the first diverged frame and its reason, or None. In a chunk of more than
        ``VECTORISE_FRAMES`` frames that are all finite and bounded and in which no window's NIS
        passes the limit (the usual case), it is decided from running sums over the whole chunk
        at once; shorter chunks are checked frame by frame (cheaper than the arrays' set-up)."""
        t, nis, m = np.asarray(t, np.float64), np.asarray(nis, np.float64), np.asarray(m, np.int64)
        if t.size > VECTORISE_FRAMES and finite.all() and not (posterior_max_abs > DIVERGED_MM).any():
            add = (m > 0) & np.isfinite(nis)
            ht = np.array([h[0] for h in self._hist] + list(t[add]))
            hn = np.concatenate([[h[1] for h in self._hist], nis[add]])
            hm = np.concatenate([[h[2] for h in self._hist], m[add]])
            n_hist = len(self._hist)
            hi = n_hist + np.cumsum(add)                      # entries added up to and including each frame
            lo = np.searchsorted(ht, t - WINDOW_S, side="left")   # the window's first entry at each frame
            cn = np.concatenate([[0.0], np.cumsum(hn)])
            cm = np.concatenate([[0.0], np.cumsum(hm)])
            s_n, s_m = cn[hi] - cn[lo], cm[hi] - cm[lo]
            last, first = np.maximum(hi - 1, 0), np.minimum(lo, np.maximum(hi - 1, 0))
            span = np.where(hi > lo, ht[last] - ht[first], -np.inf) if ht.size else np.full(t.size, -np.inf)
            with np.errstate(invalid="ignore", divide="ignore"):
                over = (s_m >= 10) & (span >= 0.5 * WINDOW_S) & (s_n / np.where(s_m > 0, s_m, 1) > NIS_LIMIT)
            if not over.any():
                keep = int(lo[-1])                            # the window left after the chunk
                self._hist = list(zip(ht[keep:].tolist(), hn[keep:].tolist(), hm[keep:].astype(int).tolist()))
                self._sum[:] = (float(hn[keep:].sum()), float(hm[keep:].sum()))
                self._bad = False
                return None
        first = None
        for i in range(t.size):
            reason = self.check(k0 + i, float(t[i]), float(nis[i]), int(m[i]), float(posterior_max_abs[i]),
                                bool(finite[i]))
            if reason is not None and first is None:
                first = (k0 + i, reason)
        return first

    def _flag(self, k: int, t: float, reason: str) -> str:
        self.codes[k] = max(self.codes[k], WARNED)
        if not self._bad:                           # one event per episode
            self.events.append((k, float(t), reason))
        self._bad = True
        return reason


def act_on_divergence(est, monitor: HealthMonitor, k: int, t: np.ndarray, reason: str) -> None:
    """The config's ``on_divergence`` at frame ``k``."""
    action = est.config.on_divergence
    if action == "stop":
        raise Diverged(f"frame {k} (t = {t[k]:.4g} s): the filter diverged: {reason} (on_divergence = 'stop')")
    if action == "reset":
        est.reinitialise()
        est.gaps.pop()                                   # a reset, not a pause
        monitor.codes[k] = RESET
        monitor.restart()
