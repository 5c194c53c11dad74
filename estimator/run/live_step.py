"""One frame of a live run on a run's state, shared by its frame path and the decisions taken
beside it (:class:`estimator.run.live.LiveFilter`).

- :class:`FrameRow`: one frame as the frame loop records it, with the model's predictions made at it;
- :class:`Window`: the last frames' arrays the predictions ahead read;
- :class:`Bundle`: a run's estimator, acquisition and health monitor (what a decision copies);
- :class:`FrameStepper`: a frame after its update, as :func:`estimator.filter.loop.step_frames`
  does it, and the model's predictions at the horizons;
- :func:`decide_in_process`: a decision in a worker process (:class:`concurrent.futures.ProcessPoolExecutor`).
"""

from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass

import numpy as np

from common.threads import one_blas_thread
from common.units import rad_s_to_hz
from estimator.filter.estimator import MembraneEstimator
from estimator.filter.health import HealthMonitor, act_on_divergence
from estimator.online.acquisition import Acquisition
from estimator.run.filter_run import run_filter

__all__ = ["LiveFrame", "lead_frames", "FrameRow", "Window", "Bundle", "FrameStepper", "decide_in_process", "rebuild_in_process", "warm_worker",
           "fresh_bundle"]


def lead_frames(horizon_s: float, frame_interval_s: float) -> int:
    """The frames ahead a horizon predicts at a steady frame rate: the first frame at least
    ``horizon_s`` after the one it is made at (the results' rule,
    :func:`estimator.run.horizon.lead_source_frames`)."""
    return max(0, math.ceil((float(horizon_s) - 1e-9) / float(frame_interval_s) - 1e-9))


@dataclass(frozen=True, eq=False)
class LiveFrame:
    """What a live run knows after frame ``k`` (M markers, H horizons).

    Attributes
    ----------
    k : int
        The frame's index in the run (frames stepped, the dropped ones not counted).
    t : float
        Its time, s.
    prior_mm, prior_std_mm, posterior_mm, posterior_std_mm : ndarray of shape (M,)
    used, rejected : ndarray of bool, shape (M,)
    t_target_s : ndarray of shape (H,)
        The times the predictions ahead are for: ``t`` plus each horizon's whole frames.
    ahead_mm : ndarray of shape (H, M)
        The deflections predicted there (as the results' ``ahead_mm`` of those frames).
    ahead_std_mm : ndarray of shape (H, M)
        The model's standard deviation of the prediction there (not calibrated).
    locked : bool
        The results' ``locked`` of this frame.
    pending : bool
        A decision was being taken beside the frame path (its result not yet handed over).
    handed_over : bool
        The estimator was replaced by a decision's result at the start of this frame.
    """

    k: int
    t: float
    prior_mm: np.ndarray
    prior_std_mm: np.ndarray
    posterior_mm: np.ndarray
    posterior_std_mm: np.ndarray
    used: np.ndarray
    rejected: np.ndarray
    t_target_s: np.ndarray
    ahead_mm: np.ndarray
    ahead_std_mm: np.ndarray
    locked: bool
    pending: bool
    handed_over: bool


@dataclass(eq=False)
class FrameRow:
    """One frame as the frame loop records it (:class:`estimator.filter.frames.FrameRecord`'s
    fields), with the model's predictions made at it."""

    t: float
    prior: np.ndarray
    prior_std: np.ndarray
    post: np.ndarray
    post_std: np.ndarray
    used: np.ndarray
    rejected: np.ndarray
    ll: float
    nis: float
    state: np.ndarray
    omega_hz: np.ndarray
    omega_std_hz: np.ndarray
    omega_ref: np.ndarray
    health: int
    model: np.ndarray          # (H, M) the model's prediction of each horizon's frame, made here
    model_std: np.ndarray      # (H, M)


class Window:
    """The last ``cap`` frames' times, posteriors, fundamentals and model predictions, in arrays
    (twice the room, moved back when full: a frame costs no allocation)."""

    def __init__(self, cap: int, n_markers: int, n_horizons: int, n_fund: int):
        self.cap, self.s, self.n = cap, 0, 0
        self.t = np.empty(2 * cap)
        self.post = np.empty((2 * cap, n_markers))
        self.omega = np.empty((2 * cap, n_fund))
        self.model = np.empty((n_horizons, 2 * cap, n_markers))

    def push(self, row: FrameRow) -> None:
        if self.s + self.n == self.t.size:                  # full: the last cap - 1 frames moved back
            keep = self.cap - 1
            a = self.s + self.n - keep
            for arr in (self.t, self.post, self.omega):
                arr[:keep] = arr[a:a + keep]
            self.model[:, :keep] = self.model[:, a:a + keep]
            self.s, self.n = 0, keep
        self.put(self.s + self.n, row)
        self.n += 1
        if self.n > self.cap:
            self.s, self.n = self.s + 1, self.cap

    def put(self, i: int, row: FrameRow) -> None:
        self.t[i], self.post[i], self.omega[i], self.model[:, i] = row.t, row.post, row.omega_hz, row.model

    def replace_last(self, rows: list) -> None:
        """The last ``len(rows)`` frames' entries replaced (those the window still holds)."""
        w = min(len(rows), self.n)
        for q, row in enumerate(rows[len(rows) - w:]):
            self.put(self.s + self.n - w + q, row)

    def view(self, arr):
        return arr[:, self.s:self.s + self.n] if arr is self.model else arr[self.s:self.s + self.n]


class Bundle:
    """A run's estimator, acquisition and health monitor: what a decision copies."""

    def __init__(self, est: MembraneEstimator, online: Acquisition, monitor: HealthMonitor):
        self.est, self.online, self.monitor = est, online, monitor
        self.phi: dict = {}            # the model's transitions over the leads, per fundamentals
        self.phi_of = None             # the dynamics they are of

    def copy(self) -> Bundle:
        other = copy.deepcopy(self)
        other.phi, other.phi_of = {}, None
        return other


class FrameStepper:
    """A frame of a run of ``config`` after its update, with the model's predictions at the
    leads ``leads`` (whole frames of ``dt`` s)."""

    def __init__(self, config, leads: np.ndarray, dt: float, std_points=None):
        self.config, self.leads, self.dt = config, np.asarray(leads, np.int64), float(dt)
        self.meas = np.array(config.measurement, dtype=np.int64)
        #: the markers whose predictions' standard deviations are read out (None: every one; the
        #: others' are NaN): a live run needs those it publishes
        pts = None if std_points is None else np.asarray(std_points, np.int64)
        self.std_points = None if pts is None or np.array_equal(pts, np.arange(config.n_markers)) else pts

    def update(self, b: Bundle, t: float, u_all: np.ndarray):
        """The prior at every marker and the update by the frame's measurements ``u_all`` (every marker's)."""
        prior, prior_std = b.est.estimate(t, return_std=True)
        return prior, prior_std, b.est.update(u_all[self.meas], None, t)

    def finish(self, b: Bundle, k: int, t: float, u_all, report, prior, prior_std, *, decide: bool) -> FrameRow:
        """Frame ``k`` after its update, as :func:`estimator.filter.loop.step_frames` does it: the
        acquisition offered the measurements, the posterior read out, the health monitor; the
        model's predictions made here; the row kept."""
        est, c, n = b.est, self.config, self.config.n_markers
        u = u_all[self.meas]
        if b.online is not None:
            b.online.offer(est, t, np.where(report.used, u, np.nan), u, decide=decide)
        post, post_std = est.deflection_at(est.H_markers)
        used, rejected = np.zeros(n, bool), np.zeros(n, bool)
        used[self.meas], rejected[self.meas] = report.used, report.rejected
        n_fund = 2 if c.respiratory else 1
        state, omega_ref = est.x.copy(), est.omega_ref.copy()
        model, model_std = self.model_ahead(b, t, state, omega_ref)
        finite = bool(np.isfinite(est.x).all() and np.isfinite(np.diag(est.P)).all())
        b.monitor.ensure(k)
        reason = b.monitor.check(k, t, report.nis, int(used.sum()), float(np.nanmax(np.abs(post), initial=0.0)), finite)
        if reason is not None:
            act_on_divergence(est, b.monitor, k, {k: t}, reason)
        row = FrameRow(t, prior, prior_std, post, post_std, used, rejected, float(report.log_likelihood), float(report.nis),
                   state, rad_s_to_hz(est.omegas[:n_fund]).copy(), rad_s_to_hz(est.omegas_std[:n_fund]).copy(),
                   omega_ref, int(b.monitor.codes[k]), model, model_std)
        return row

    def model_ahead(self, b: Bundle, t: float, state, omega_ref):
        """The model's prediction of each horizon's frame from this frame's posterior ``state``, as
        :func:`estimator.run.ahead.ahead_predictions` makes it (the one-frame transition to the
        lead's power), and its standard deviation (the filter's prediction to that time)."""
        est = b.est
        dyn = est.dynamics
        if b.phi_of is not dyn:
            b.phi, b.phi_of = {}, dyn
        om = tuple(float(w) for w in omega_ref)
        om_arg = None if om == tuple(dyn.omegas) else om
        H, M = self.leads.size, self.config.n_markers
        mean, std = np.full((H, M), np.nan), np.full((H, M), np.nan)
        static = est.H_markers[:, est.n_ef:]
        for h, L in enumerate(self.leads):
            key = (om, int(L))
            G = b.phi.get(key)
            if G is None:
                if L == 0:
                    Phi = dyn.transition(0.0, om_arg)
                else:
                    one = b.phi.get((om, "one"))
                    if one is None:
                        one = b.phi[(om, "one")] = dyn.transition(self.dt, om_arg)
                    Phi = np.linalg.matrix_power(one, int(L))
                G = b.phi[key] = Phi[: est.n_ef].T @ est.psi_markers.T
                if len(b.phi) > 64 * (H + 1):          # a tracked frequency's rebins: keep the recent ones
                    for old in list(b.phi)[: len(b.phi) // 2]:
                        del b.phi[old]
                    b.phi[key] = G
            mean[h] = state[: est.n_base] @ G
            if static.shape[1]:
                mean[h] += state[est.static_start:] @ static.T
            pts = self.std_points
            if L == 0:
                rows = est.H_markers if pts is None else est.H_markers[pts]
                if pts is None:
                    std[h] = est.deflection_at(rows)[1]
                else:
                    std[h, pts] = est.deflection_at(rows)[1]
            elif not est.config.is_pause(L * self.dt):
                if pts is None:
                    std[h] = est.estimate(t + L * self.dt, return_std=True)[1]
                else:
                    std[h, pts] = est.deflection_at(est.H_markers[pts], t + L * self.dt)[1]
        return mean, std



def decide_in_process(stepper: FrameStepper, bundle: Bundle, args) -> tuple[Bundle, FrameRow]:
    """Frame ``args = (k, t, u_all, report, prior, prior_std)`` of ``bundle`` finished with its
    decision (in a worker process): the bundle after it and the frame's row."""
    k, t, u_all, report, prior, prior_std = args
    with one_blas_thread():
        row = stepper.finish(bundle, k, t, u_all, report, prior, prior_std, decide=True)
    return bundle, row


def fresh_bundle(config) -> Bundle:
    """A new run's estimator, acquisition and health monitor."""
    return Bundle(MembraneEstimator(config), Acquisition(config), HealthMonitor(64))


def rebuild_in_process(stepper: FrameStepper, bundle: Bundle, frames) -> tuple[Bundle, list[FrameRow]]:
    """A new model's run (``bundle``, fresh) over the kept frames ``(k, t, u_all)``: the bundle after
    them and their rows (in a worker process: a model change takes effect at a frame boundary)."""
    rows = []
    with one_blas_thread():
        for k, t, u_all in frames:
            prior, prior_std, report = stepper.update(bundle, t, u_all)
            rows.append(stepper.finish(bundle, k, t, u_all, report, prior, prior_std, decide=True))
    return bundle, rows


def warm_worker(config) -> int:
    """A worker process made ready for decisions: its compiled kernels loaded (a short run of
    ``config``), and a lower priority than the frame path's process."""
    try:
        os.nice(5)
    except OSError:
        pass
    t = np.arange(40) / 50.0
    rng = np.random.default_rng(0)
    run_filter(config, t, rng.normal(0, 0.1, (t.size, config.n_markers)), horizons_s=())
    return os.getpid()
