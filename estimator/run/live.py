"""A live run: the estimator stepped frame by frame as the frames arrive.

:class:`LiveFilter` is the frame path of ``membrane live``. Each frame (:meth:`LiveFilter.step`)
it predicts the frame (the prior at every marker, which the tracker searches with), takes the
frame's measured deflections, updates, and makes the predictions ahead at the run's horizons as a
whole run's results make them (:func:`estimator.run.filter_run.run_filter`: the model's
prediction combined with the motion a period before, :func:`estimator.run.horizon.safe_ahead_last`,
and ``locked``), from the frames so far::

    live = LiveFilter(config, horizons_s=(0.1,), frame_interval_s=1 / 72)
    frame = live.step(t, lambda prior, prior_std: measured_now)
    frame.ahead_mm[0]          # every marker at t + 0.1 s (the first frame at or after it)

The decisions that take longer than a frame (the acquisition's spectrum, the re-filter of its span,
``mu``'s identification: 0.1-0.4 s) never run on the frame path. Where one is due, the estimator,
its acquisition and its health monitor are copied, the decision is taken on the copy in a thread
beside the frame path, and the copy is stepped on through the frames that arrived meanwhile, on
their measurements. At the first frame boundary after it is done, the copy replaces the running
estimator (:attr:`LiveFilter.handovers`): from there on, every state and prediction is the one a
whole run over the same measurements has. The frames between a decision and its handover
(``LiveFrame.pending``) were predicted by the estimator before the decision.
"""

from __future__ import annotations

import collections
import copy
import math
import multiprocessing
import sys
import threading
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from common.threads import one_blas_thread
from common.units import period_s
from estimator.filter.estimator import MembraneEstimator
from estimator.filter.frames import FrameRecord
from estimator.filter.health import HealthMonitor
from estimator.model.config import MembraneConfig
from estimator.online.acquisition import Acquisition
from estimator.run.filter_run import FilterRun, filter_run_of
from estimator.run.horizon import RunHistory, frequency_known, locked_frames, provisional_period, safe_ahead_last
from estimator.run.live_step import (
    Bundle,
    FrameRow,
    FrameStepper,
    LiveFrame,
    Window,
    decide_in_process,
    fresh_bundle,
    lead_frames,
    rebuild_in_process,
    warm_worker,
)

__all__ = ["LiveFilter", "LiveFrame", "lead_frames", "SWITCH_INTERVAL_S"]

#: The interpreter's switch interval while a decision runs beside the frame path, s (Python's
#: default 5 ms: the frame path would wait up to that for the decision's thread at each switch).
SWITCH_INTERVAL_S = 0.0005


class _Decision:
    """A decision taken on a copy beside the frame path, and the frames stepped on after it."""

    def __init__(self, bundle: Bundle, k0: int):
        self.bundle, self.k0 = bundle, k0
        self.rows: list[FrameRow] = []
        self.n_before_log = 1                 # rows before the logged frames': the decision's frame (a model
        self.config: MembraneConfig | None = None    # change: the kept frames); and its new model
        self.stepper: FrameStepper | None = None
        self.done = threading.Event()
        self.error: BaseException | None = None


class LiveFilter:
    """The estimator of ``config`` stepped as frames arrive (see the module docstring).

    Parameters
    ----------
    config : MembraneConfig
    horizons_s : sequence of float
        The leads predicted at every frame, s.
    frame_interval_s : float
        The frame rate's interval: the predictions ahead are for whole frames ahead
        (:func:`lead_frames`), and the combination with the motion a period before reads it.
    decisions : {'process', 'thread', 'inline'}
        Where the decisions are taken: in a worker process (default: the frame path never waits
        for the interpreter's lock), a thread of this process, or on the frame path as a whole
        run takes them (the frame that decides is late). The worker process is started by
        ``multiprocessing``'s forkserver: a script that makes a ``LiveFilter`` must keep its own
        work under ``if __name__ == "__main__":`` (the standard rule).
    keep_record : bool
        Keep every frame for :meth:`filter_run` (the results so far; memory grows with the run).
    window_s : float, optional
        How far back the predictions ahead read the past (default: 10 s and twice the longest
        horizon; the whole run's reads a few cardiac periods and the lead).
    backend : str, optional
        The estimator's (:class:`MembraneEstimator`).
    std_points : sequence of int, optional
        The markers whose predictions' standard deviations :class:`LiveFrame` reads out (default
        every one; the others' NaN): the ones a live run publishes.
    """

    def __init__(self, config: MembraneConfig, horizons_s, frame_interval_s: float, *, decisions: str = "process",
                 keep_record: bool = False, window_s: float | None = None, backend: str | None = None,
                 std_points=None):
        dt = float(frame_interval_s)
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"frame_interval_s must be a positive number of seconds, got {frame_interval_s!r}")
        h = np.asarray(horizons_s, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(h)) or np.any(h < 0):
            raise ValueError(f"horizons_s must be non-negative seconds, got {list(horizons_s)!r}")
        self.config, self.horizons_s, self.dt = config, h, dt
        self.leads = np.array([lead_frames(x, dt) for x in h], dtype=np.int64)
        if decisions not in ("process", "thread", "inline"):
            raise ValueError(f"decisions must be 'process', 'thread' or 'inline', got {decisions!r}")
        self.decisions, self.keep_record = decisions, bool(keep_record)
        self.background = decisions != "inline"
        self.std_points = std_points
        self._stepper = FrameStepper(config, self.leads, dt, std_points)
        span = (10.0 if window_s is None else float(window_s)) + 2 * float(h.max(initial=0.0))
        self._cap = int(math.ceil(span / dt)) + int(self.leads.max(initial=0)) + 2
        self._b = Bundle(MembraneEstimator(config, backend=backend), Acquisition(config), HealthMonitor(64))
        self._guess_period = period_s(config.omega)
        self.k = 0
        self._win = Window(self._cap, config.n_markers, h.size, 2 if config.respiratory else 1)
        self._rows: list[FrameRow] = []                # every frame (keep_record)
        self._motion: list[tuple[float, float]] = []   # (t, mean posterior) of the segment, until known
        self._periods: dict[int, tuple] = {}     # block -> (period, time it was found at)
        self._job: _Decision | None = None
        self._log: list[tuple[int, float, np.ndarray]] = []     # frames measured while a decision runs
        self._kept: collections.deque = collections.deque(maxlen=self._cap)   # (k, t, u_all) of the window
        self._rebuild_next: MembraneConfig | None = None
        self._move_next: MembraneConfig | None = None
        self.rebuilds: list[tuple[int, int]] = []       # (first frame re-run, frame handed over at)
        self._lock = threading.Lock()
        self.handovers: list[tuple[int, int]] = []      # (frame decided at, frame handed over at)
        self._pool = None
        if decisions == "process":             # started now, its kernels loaded before the first decision
            self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("forkserver"))
            self._warm = self._pool.submit(warm_worker, config)

    def ready(self, timeout: float | None = None) -> None:
        """Wait until the decisions' worker process is ready (its kernels loaded)."""
        if self._pool is not None:
            self._warm.result(timeout)

    # ----------------------------------------------------------------- public
    @property
    def estimator(self) -> MembraneEstimator:
        """The running estimator (replaced at each handover)."""
        return self._b.est

    @property
    def acquisition(self) -> Acquisition:
        return self._b.online

    @property
    def pending(self) -> bool:
        """Whether a decision is being taken beside the frame path."""
        return self._job is not None

    def step(self, t: float, measure) -> LiveFrame:
        """Frame ``k`` at time ``t`` (s, after the last): ``measure(prior_mm, prior_std_mm)`` (every
        marker's) returns the frame's measured deflections (n_markers,), NaN where missing."""
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"frame time {t!r} is not finite")
        handed = self._take_decision()
        if self._rebuild_next is not None and self._job is None:
            self._start_rebuild(self._rebuild_next)
        if self._move_next is not None and self._job is None:
            self._move_points()
        b, k = self._b, self.k
        if b.est.t is not None and t <= b.est.t:
            raise ValueError(f"frame time {t:.6f} s is not after the last frame's ({b.est.t:.6f} s)")
        with one_blas_thread():
            prior, prior_std = b.est.estimate(t, return_std=True)
            u_all = np.array(measure(prior.copy(), prior_std.copy()), dtype=np.float64).reshape(-1)
            if u_all.shape != (self.config.n_markers,):
                raise ValueError(f"the frame's measurements have shape {u_all.shape}, expected "
                                 f"({self.config.n_markers},)")
            report = b.est.update(u_all[self._stepper.meas], None, t)
            due = (b.online is not None and not b.online.done and t >= b.online.next_due(b.est))
            decide = not self.background or (not due and self._job is None)
            if self.background and due and self._job is None:
                self._start_decision(b, k, t, u_all, report, prior, prior_std)
            elif self._job is not None:
                with self._lock:
                    self._log.append((k, t, u_all))
            row = self._finish(b, k, t, u_all, report, prior, prior_std, decide=decide)
        self._kept.append((k, t, u_all))
        return self._publishable(row, handed)

    def rebuild(self, config: MembraneConfig) -> None:
        """Change the model: a run of ``config`` over the frames the window keeps (their
        measurements), beside the frame path like a decision and stepped on through the frames that
        arrive meanwhile, replaces the running estimator at the first frame boundary after it is
        ready (:attr:`rebuilds`). It starts from the fundamentals found so far (no acquisition
        again, ``mu`` as given). The record (:meth:`filter_run`) is then the new model's run, from
        the first frame it re-ran: a run's results are of one model. A change asked while another
        is being made replaces it."""
        if config.n_markers != self.config.n_markers or tuple(config.measurement) != tuple(self.config.measurement):
            raise ValueError("a model change keeps the markers and the measurement markers")
        omegas = self._b.est.omegas
        self._rebuild_next = config.replace(
            omega=float(omegas[0]), acquire_s=None, identify_mu=False,
            omega_resp=float(omegas[1]) if config.respiratory and len(omegas) > 1 else config.omega_resp)

    def move_points(self, config: MembraneConfig) -> None:
        """Read the markers that are not measurements out at ``config``'s positions from the next
        frame boundary on (when no decision is pending): the state is unchanged
        (:meth:`estimator.MembraneEstimator.move_read_out`)."""
        if tuple(config.measurement) != tuple(self.config.measurement):
            raise ValueError("move_points moves the markers that are not measurements, and only those")
        self._move_next = config

    def _move_points(self) -> None:
        cfg, self._move_next = self._move_next, None
        self._b.est.move_read_out(cfg)
        self._b.phi, self._b.phi_of = {}, None
        self._switch_config(cfg)

    def _start_rebuild(self, cfg: MembraneConfig) -> None:
        self._rebuild_next = None
        frames = [(k, t, u.copy()) for k, t, u in self._kept]
        job = _Decision(fresh_bundle(cfg), frames[0][0] if frames else self.k)
        job.config, job.stepper = cfg, FrameStepper(cfg, self.leads, self.dt, self.std_points)
        self._job = job
        self._log = []
        if not self.background:                   # on the frame path, as the decisions are
            self._rebuild(job, frames)
            self._take_decision()
            return
        threading.Thread(target=self._rebuild, args=(job, frames), name="membrane-rebuild", daemon=True).start()

    def _rebuild(self, job: _Decision, frames) -> None:
        try:
            if self._pool is not None:
                job.bundle, rows = self._pool.submit(rebuild_in_process, job.stepper, job.bundle, frames).result()
            else:
                job.bundle, rows = rebuild_in_process(job.stepper, job.bundle, frames)
            job.rows.extend(rows)
            job.n_before_log = len(rows)
            with one_blas_thread():
                self._catch_up(job, stop_short=True)
        except BaseException as e:
            job.error = e
        finally:
            job.done.set()

    def _switch_config(self, cfg: MembraneConfig) -> None:
        self.config = cfg
        self._stepper = FrameStepper(cfg, self.leads, self.dt, self.std_points)
        self._guess_period = period_s(cfg.omega)

    def filter_run(self) -> FilterRun:
        """The run so far as :func:`estimator.run.filter_run.run_filter` gives it (``keep_record``):
        the same states and predictions as a whole run over the frames' measurements (a decision
        still running beside is waited for)."""
        if not self.keep_record:
            raise ValueError("this live run keeps no record (keep_record=False)")
        if self._job is not None:
            self._job.done.wait()
            self._take_decision()
        rows = self._rows
        if not rows:
            raise ValueError("no frame has been stepped yet")
        codes = self._b.monitor.codes[: len(rows)].copy()
        rec = FrameRecord(t=np.array([r.t for r in rows]), prior_mm=np.stack([r.prior for r in rows]),
                          prior_std_mm=np.stack([r.prior_std for r in rows]), posterior_mm=np.stack([r.post for r in rows]),
                          posterior_std_mm=np.stack([r.post_std for r in rows]), used=np.stack([r.used for r in rows]),
                          rejected=np.stack([r.rejected for r in rows]), log_likelihood=np.array([r.ll for r in rows]),
                          nis=np.array([r.nis for r in rows]), states=np.stack([r.state for r in rows]), alpha_cov=None,
                          omega_hz=np.stack([r.omega_hz for r in rows]),
                          omega_std_hz=np.stack([r.omega_std_hz for r in rows]),
                          omega_ref=np.stack([r.omega_ref for r in rows]), health=codes,
                          health_events=tuple(self._b.monitor.events))
        return filter_run_of(self.config, self._b.est, self._b.online, rec, self.horizons_s)

    def close(self, timeout: float | None = None) -> None:
        """Wait for a decision being taken beside (up to ``timeout`` s) and take it; the worker
        process stopped."""
        if self._job is not None and self._job.done.wait(timeout):
            self._take_decision()
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    # -------------------------------------------------------------- a frame
    def _finish(self, b: Bundle, k: int, t: float, u_all, report, prior, prior_std, *, decide: bool) -> FrameRow:
        row = self._stepper.finish(b, k, t, u_all, report, prior, prior_std, decide=decide)
        if b is self._b:
            self._keep(row, k)
        return row

    def _keep(self, row: FrameRow, k: int) -> None:
        self._win.push(row)
        if self.keep_record:
            self._rows.append(row)
        self.k = k + 1

    # ------------------------------------------------------- predictions
    def _publishable(self, row: FrameRow, handed: bool) -> LiveFrame:
        """The frame's predictions ahead, combined as the whole run's (:func:`safe_ahead_last`)."""
        b = self._b
        history = RunHistory.of(self.config, b.est, b.online)
        win = self._win
        tw, post = win.view(win.t), win.view(win.post)
        known = bool(frequency_known(tw[-1:], history)[0])
        if not known:
            self._motion.append((row.t, float(np.nanmean(row.post)) if np.isfinite(row.post).any() else np.nan))
        elif self._motion:
            self._motion = []
        omega0 = row.omega_hz[0]
        period = 1.0 / omega0 if known and np.isfinite(omega0) and omega0 > 0 else self._provisional(history)
        ahead = row.model.copy()
        t_target = row.t + self.leads * self.dt
        n, M = tw.size, post.shape[1]
        models = win.view(win.model)
        # the past the whole run's rule reads: a period of scored frames, each a lead and a period
        # before its fallback (the frames before cost time, not a different answer)
        T = period if period is not None and np.isfinite(period) else self._guess_period
        for h, (lead, L) in enumerate(zip(self.horizons_s, self.leads)):
            if L < 2:
                continue
            a = int(np.searchsorted(tw, row.t - (2 * T + 2 * lead + 0.5)))
            m = n - a
            t_all = np.concatenate([tw[a:], row.t + self.dt * np.arange(1, L + 1)])
            model = np.full((m + L, M), np.nan)
            lo = max(a, int(L))                         # frames whose source frame is in the window
            if n > lo:
                model[lo - a:m] = models[h, lo - L:n - L]    # frame i's prediction, made at frame i - L
            model[-1] = row.model[h]
            posterior = np.concatenate([post[a:], np.full((L, M), np.nan)])
            ahead[h] = safe_ahead_last(t_all, model, posterior, float(lead), self.dt, period, self._guess_period,
                                       b.est.reinit_times, history.restart_times)
        a = int(np.searchsorted(tw, row.t - (3 * T + 1.0)))     # LOCK_PERIODS (2) and a margin
        locked = bool(locked_frames(tw[a:], history, win.view(win.omega)[a:])[-1])
        return LiveFrame(k=self.k - 1, t=row.t, prior_mm=row.prior, prior_std_mm=row.prior_std, posterior_mm=row.post,
                         posterior_std_mm=row.post_std, used=row.used, rejected=row.rejected, t_target_s=t_target,
                         ahead_mm=ahead, ahead_std_mm=row.model_std, locked=locked, pending=self._job is not None,
                         handed_over=handed)

    def _provisional(self, history) -> float | None:
        """The period of the motion so far while the fundamental is not known (the whole run's
        :func:`estimator.run.horizon.safe_ahead`: per block of 16 frames, from the segment's start
        up to the block's first frame that asks)."""
        block = (self.k - 1) // 16
        if block not in self._periods:
            self._periods = {block: (self._motion_period(self._win.view(self._win.t)[-1]),
                                     self._win.view(self._win.t)[-1])}
        return self._periods[block][0]

    def _motion_period(self, t_upto: float) -> float | None:
        reinit = [r for r in self._b.est.reinit_times if r is not None]
        m = [(tm, x) for tm, x in self._motion if tm <= t_upto and (not reinit or tm > reinit[-1])]
        return provisional_period(np.array([tm for tm, _ in m]), np.array([x for _, x in m])) if m else None

    # ---------------------------------------------------------- decisions
    def _start_decision(self, b: Bundle, k: int, t: float, u_all, report, prior, prior_std) -> None:
        """A copy of the run after frame ``k``'s update decides, beside the frame path, and steps on
        through the frames logged meanwhile."""
        job = _Decision(b.copy(), k)
        self._job = job
        self._log = []
        args = (k, t, u_all.copy(), copy.deepcopy(report), prior.copy(), prior_std.copy())
        if self._pool is None and sys.getswitchinterval() > SWITCH_INTERVAL_S:       # the frame path waits less for the interpreter
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        threading.Thread(target=self._decide, args=(job, args), name="membrane-decision", daemon=True).start()

    def _decide(self, job: _Decision, args) -> None:
        try:
            if self._pool is not None:          # pickled here, off the frame path
                job.bundle, row = self._pool.submit(decide_in_process, self._stepper, job.bundle, args).result()
                job.rows.append(row)
            else:
                with one_blas_thread():
                    job.rows.append(self._stepper.finish(job.bundle, *args, decide=True))
            with one_blas_thread():
                self._catch_up(job, stop_short=True)
        except BaseException as e:             # handed to the frame path, which raises it
            job.error = e
        finally:
            job.done.set()

    def _catch_up(self, job: _Decision, *, stop_short: bool) -> None:
        """Step the decision's copy through the logged frames it has not seen (on their
        measurements, deciding where a decision is due)."""
        stepper = job.stepper or self._stepper
        while True:
            with self._lock:
                todo = self._log[len(job.rows) - job.n_before_log:]
            if not todo:
                return
            for k, t, u_all in todo:
                b = job.bundle
                prior, prior_std, report = stepper.update(b, t, u_all)
                job.rows.append(stepper.finish(b, k, t, u_all, report, prior, prior_std, decide=True))
            if not stop_short:
                return

    def _take_decision(self) -> bool:
        """At a frame boundary: a decision that is done replaces the running estimator (stepped
        through the last logged frames here); True where it did."""
        job = self._job
        if job is None or not job.done.is_set():
            return False
        self._job = None
        if job.error is not None:
            raise RuntimeError(f"the decision at frame {job.k0} failed: {job.error}") from job.error
        with one_blas_thread():
            self._catch_up(job, stop_short=False)
        if job.config is not None:                    # a model change: the record is the new model's run
            self._switch_config(job.config)
            if self.keep_record:
                self._rows = []
            self.rebuilds.append((job.k0, self.k))
        self._b = job.bundle
        # the frames from the decision on are the copy's: the window's and the record's rows replaced
        n = len(job.rows)
        first = self.k - n
        if self.keep_record:
            self._rows[max(first, 0):] = job.rows
        self._win.replace_last(job.rows)
        replaced = {r.t: r for r in job.rows}
        self._motion = [(tm, float(np.nanmean(replaced[tm].post)) if tm in replaced and
                         np.isfinite(replaced[tm].post).any() else (np.nan if tm in replaced else x))
                        for tm, x in self._motion]
        for block, (_, at) in list(self._periods.items()):     # found from frames the copy replaced: again
            if at >= job.rows[0].t:
                self._periods[block] = (self._motion_period(at), at)
        self._log = []
        if job.config is None:
            self.handovers.append((job.k0, self.k))
        return True
