"""The live loop: each frame on its own time, grab, track (the estimator guiding it), filter,
predict at the horizons and the points, publish at once.

:func:`live_setup` builds what a run of the input starts from, as ``membrane run`` does
(:func:`app.pipeline.run.recording_setup`; a tracks file's geometry), and :func:`run_live` follows
a source's frames through :class:`estimator.run.live.LiveFilter` until the source ends or
``should_stop`` says why to stop. Everything that takes longer than a frame runs beside the frame
path (the estimator's decisions; the images' decoding in the source's thread). The results so far
(``membrane run --smooth off``'s, from the frames stepped) are :meth:`LiveRun.results`.
"""

from __future__ import annotations

import collections
import copy
import time
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from estimator.run.live import LiveFilter, LiveFrame
from formats import MembraneFrame

from ..pipeline.geometry import marker_geometry, reported_frame
from ..pipeline.run import assemble_results, measured_deflections, recording_setup, tracks_measurement
from ..pipeline.surfaces import padded
from .source import Ended, FrameQueue
from .stream import FORMAT, MODEL_KEYS, VERSION, finite_lists, latency_summary, model_changes

__all__ = ["LiveSetup", "LiveRun", "live_setup", "run_live", "frame_message"]


@dataclass(eq=False)
class LiveSetup:
    """What a live run of an input starts from.

    Attributes
    ----------
    config : estimator.MembraneConfig
    frame : formats.MembraneFrame
        The rim's frame (3-D positions are the rest points moved along its normal).
    xy_mm : ndarray of shape (n, 2)
        Every point's membrane coordinates (the points of interest first).
    n_poi : int
    published : ndarray of int
        The points whose 3-D predictions each message holds: the points of interest, else every point.
    measure : callable(Grabbed, prior_mm, prior_std_mm) -> (deflections (n,), tracking rejected (n,) or None)
    eye : ndarray of shape (3,) or None
        Between the cameras (the results' reported plane is seen from there).
    """

    config: object
    frame: MembraneFrame
    xy_mm: np.ndarray
    n_poi: int
    published: np.ndarray
    measure: object
    eye: np.ndarray | None = None
    frame_interval_s: float = 1 / 72
    warm_up: object = None
    placed_xy: np.ndarray | None = None

    @property
    def read_xy(self) -> np.ndarray:
        """Where the points are read out now: the points of interest placed in the plane the run
        found so far (:func:`place_points`), the others as found."""
        return self.xy_mm if self.placed_xy is None else self.placed_xy


def live_setup(source, plan, *, log=print) -> LiveSetup:
    """The set-up of a live run of ``source`` (a :class:`vision.recording.Recording`, or frames from
    cameras standing in for one, or :class:`formats.Tracks`) by the run plan ``plan``."""
    dt = _interval(source.t)
    if hasattr(source, "gray"):
        cal, vis, config = recording_setup(source, plan.model, log=log, **plan.selection, **plan.vision)
        P, n = vis.n_poi, vis.xy_mm.shape[0]
        cols = slice(0, n) if vis.tracks_all else slice(P, n)

        def measure(g, prior, prior_std):
            ft = vis.tracker.track(g.left, g.right, float(g.t), prior[cols], prior_std[cols])
            ft = ft if vis.tracks_all else padded(ft, P)
            return measured_deflections(vis.frame, ft), ft.rejected

        def warm_up():                  # the tracker's first frames, on a copy (its compiled parts loaded)
            m = cols.stop - cols.start
            spare = copy.deepcopy(vis.tracker)
            for k in range(min(4, source.n_frames)):
                left, right = source.gray(k)
                spare.track(left, right, float(source.t[k]), np.zeros(m), np.full(m, 5.0))

        pub = np.arange(P) if P else np.arange(n)
        return LiveSetup(config, vis.frame, vis.xy_mm, P, pub, measure, 0.5 * cal.right_center, dt, warm_up)
    geo = marker_geometry(source)
    meas = tracks_measurement(source, **plan.selection)
    config = geo.config(meas, plan.model)
    poi = np.asarray(source.extra.get("is_point_of_interest", np.zeros(source.n_markers, bool)), bool)
    frame = geo.frame_for(plan.model)

    def measure(g, prior, prior_std):
        return frame.to_membrane(np.asarray(g.positions_mm, float))[1], None

    pub = np.flatnonzero(poi) if poi.any() else np.arange(source.n_markers)
    return LiveSetup(config, frame, geo.xy_mm, int(poi.sum()), pub, measure, None, dt)


def _interval(t) -> float:
    t = np.asarray(t, float)
    if t.size < 2:
        raise ValueError("a live replay needs at least two frames (its frame interval)")
    return float(np.median(np.diff(t)))


@dataclass(eq=False)
class LiveRun:
    """A live run's counts, latencies and (with ``keep``) its frames."""

    setup: LiveSetup
    live: LiveFilter
    frames: int = 0
    dropped: int = 0
    reason: str = ""
    latency_s: collections.deque = field(default_factory=lambda: collections.deque(maxlen=1_000_000))
    frame_t: collections.deque = field(default_factory=lambda: collections.deque(maxlen=1_000_000))
    measured: list = field(default_factory=list)
    tracking_rejected: list = field(default_factory=list)
    rss_mb: list = field(default_factory=list)
    handovers: list = field(default_factory=list)

    def results(self):
        """``membrane run --smooth off``'s results of the frames stepped so far (None: none)."""
        if not self.frames or not self.live.keep_record:
            return None
        s = self.setup
        run = self.live.filter_run()
        n = run.t.size                  # (after a model change, the record is the new model's last frames)
        rej = None
        if self.tracking_rejected and self.tracking_rejected[0] is not None:
            rej = np.stack(self.tracking_rejected[-n:])
        res = assemble_results(run, s.frame, s.read_xy, np.stack(self.measured[-n:]), tracking_rejected=rej,
                               seen_from=s.eye)
        if s.n_poi:
            res.extra["is_point_of_interest"] = np.arange(s.xy_mm.shape[0]) < s.n_poi
        return res

    def summary(self) -> dict:
        """The frames, drops and latencies (capture to publish) in ms, and the resident memory."""
        t = np.array(self.frame_t)
        out = {"frames": self.frames, "dropped": self.dropped, "reason": self.reason,
               "latency": latency_summary(list(self.latency_s), skip_until_s=(t[0] + 1.0) if t.size else None, t=t),
               "decisions": [list(h) for h in self.live.handovers]}
        if self.rss_mb:
            out["rss_mb_first_last_max"] = [self.rss_mb[0], self.rss_mb[-1], max(self.rss_mb)]
        return out


def frame_message(setup: LiveSetup, f: LiveFrame, g, dropped: int, horizons_s, tracking_rejected=None,
                  model=None) -> dict:
    """The stream's message of frame ``f`` (docs/formats.md, "The live stream"), without its
    ``t_publish_s``."""
    fr = setup.frame
    model = setup.config if model is None else model
    n = np.asarray(fr.normal, float)
    pts = setup.published
    rest = fr.to_world(setup.read_xy[pts])                                 # (P, 3)
    pos = rest[None] + f.ahead_mm[:, pts, None] * n                        # (H, P, 3)
    lateral = model.sigma_v_mm ** 2 * (np.eye(3) - np.outer(n, n))
    cov = (f.ahead_std_mm[:, pts] ** 2)[..., None, None] * np.outer(n, n) + lateral
    meas = np.asarray(setup.config.measurement)
    return {
        "format": FORMAT, "version": VERSION, "kind": "frame",
        "frame": int(g.index), "step": int(f.k), "t_s": float(f.t), "t_capture_s": float(g.t_capture_s),
        "locked": bool(f.locked), "pending": bool(f.pending), "dropped": int(dropped),
        "horizons_s": finite_lists(horizons_s), "t_target_s": finite_lists(f.t_target_s),
        "points": pts.tolist(), "point_xy_mm": finite_lists(setup.read_xy[pts]),
        "position_mm": finite_lists(pos), "position_cov_mm2": finite_lists(cov),
        "deflection_mm": finite_lists(f.ahead_mm[:, pts]), "deflection_std_mm": finite_lists(f.ahead_std_mm[:, pts]),
        "measured": int(f.used.sum()),
        "rejected": np.flatnonzero(f.rejected).tolist(),
        "tracking_rejected": [] if tracking_rejected is None else np.flatnonzero(tracking_rejected).tolist(),
        "n_measurement": int(meas.size),
        "model": {k: float(getattr(model, k)) for k in MODEL_KEYS},
    }


def notice(text: str) -> dict:
    """A message of the stream that says something happened (a model change asked, refused, taken)."""
    return {"format": FORMAT, "version": VERSION, "kind": "notice", "text": text, "t_publish_s": time.time()}


def end_message(run: LiveRun) -> dict:
    s = run.summary()
    return {"format": FORMAT, "version": VERSION, "kind": "end", "reason": run.reason, "frames": run.frames,
            "dropped": run.dropped, "latency_ms": s["latency"], "t_publish_s": time.time()}


def _rss_mb() -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


#: A live run's points of interest are placed again in the plane it found every this many seconds.
PLACE_EVERY_S = 1.0


def place_points(setup: LiveSetup, live: LiveFilter) -> bool:
    """The points of interest placed in the plane the run found so far, as a whole run places them
    at its end (:func:`app.pipeline.surfaces.placed_points`, from the residual frame states'
    estimate; here the current one): their read-out moves, the state does not. True where they moved."""
    if not setup.n_poi or not live.config.frame_states:
        return False
    P = setup.n_poi
    new, _, _ = reported_frame(SimpleNamespace(config=live.config, states=live.estimator.x[None]), setup.frame,
                               setup.xy_mm, seen_from=setup.eye)
    if new is setup.frame:
        return False
    xy = setup.xy_mm.copy()
    xy[:P] = setup.frame.to_membrane(new.to_world(setup.xy_mm[:P]))[0]
    if np.any(np.hypot(xy[:P, 0], xy[:P, 1]) >= setup.frame.radius_mm):
        return False
    live.move_points(live.config.replace(marker_r_mm=np.hypot(xy[:, 0], xy[:, 1]),
                                         marker_phi=np.arctan2(xy[:, 1], xy[:, 0])))
    setup.placed_xy = xy
    return True


def _warm_up(setup: LiveSetup, live: LiveFilter) -> None:
    """Everything the first frame would load, loaded before the clock starts: the decisions' worker
    process, the estimator's compiled kernels (a frame of a throwaway run) and the tracker's."""
    live.ready(timeout=120.0)
    spare = LiveFilter(setup.config, live.horizons_s, setup.frame_interval_s, decisions="inline")
    n = setup.config.n_markers
    rng = np.random.default_rng(0)
    for k in range(int(live.leads.max(initial=0)) + 8):      # far enough for every horizon's combination
        spare.step(k * setup.frame_interval_s, lambda p, s: rng.normal(0.0, 0.1, n))
    if setup.warm_up is not None:
        setup.warm_up()


def _serve_control(control, live: LiveFilter, publisher, log) -> None:
    """A model change asked on the control channel, started (or refused, saying why, on the stream)."""
    req = control.poll()
    if req is None:
        return
    try:
        changes = model_changes(req)
        live.rebuild(live.config.replace(**changes))
    except (ValueError, TypeError) as e:
        publisher.send(notice(f"model change refused: {e}"))
        log(f"live: model change refused: {e}")
        return
    publisher.send(notice("model change asked: " + ", ".join(f"{k} = {v:g}" for k, v in changes.items())))


def run_live(setup: LiveSetup, source, queue: FrameQueue, publisher, *, horizons_s, keep: bool = False,
             should_stop=lambda: None, decisions: str = "process", control=None, log=print) -> LiveRun:
    """Follow ``source`` (started here) frame by frame until it ends or ``should_stop()`` returns a
    reason; publish every frame's message, then the end message (see the module docstring).
    ``control`` (:class:`app.live.stream.Control`): model changes asked for, taken at frame
    boundaries (:meth:`estimator.run.live.LiveFilter.rebuild`)."""
    live = LiveFilter(setup.config, horizons_s, setup.frame_interval_s, keep_record=keep, decisions=decisions,
                      std_points=setup.published)
    _warm_up(setup, live)
    run = LiveRun(setup, live)
    source.start()
    next_rss = time.monotonic()
    next_place = -np.inf
    try:
        while True:
            why = should_stop()
            if why:
                run.reason = why
                break
            if control is not None:
                _serve_control(control, live, publisher, log)
            n_rebuilt = len(live.rebuilds)
            g = queue.get(timeout=0.2)
            if g is None:
                continue
            if isinstance(g, Ended):
                run.reason = g.reason
                if g.error:
                    log(f"live: the source failed: {g.reason}")
                break
            rej = [None]

            def measure(prior, prior_std, g=g):
                u, rej[0] = setup.measure(g, prior, prior_std)
                if keep:
                    run.measured.append(u)
                    run.tracking_rejected.append(rej[0])
                return u

            f = live.step(g.t, measure)
            if setup.n_poi and g.t >= next_place:
                place_points(setup, live)              # read out from the next frame on
                next_place = g.t + PLACE_EVERY_S
            run.dropped = queue.dropped
            if len(live.rebuilds) != n_rebuilt:
                k0, k1 = live.rebuilds[-1]
                publisher.send(notice(f"model changed at frame {g.index} (re-run from step {k0})"))
                log(f"live: model changed at frame {g.index}: " + ", ".join(
                    f"{k} {getattr(live.config, k):g}" for k in MODEL_KEYS))
            msg = frame_message(setup, f, g, run.dropped, live.horizons_s, rej[0], model=live.config)
            msg["t_publish_s"] = t_pub = time.time()
            publisher.send(msg)
            run.frames += 1
            run.latency_s.append(t_pub - g.t_capture_s)
            run.frame_t.append(g.t)
            if time.monotonic() >= next_rss:
                run.rss_mb.append(_rss_mb())
                next_rss += 1.0
    finally:
        source.stop()
        run.dropped = queue.dropped
        run.rss_mb.append(_rss_mb())
        live.close(timeout=5.0)
        if not run.reason:
            run.reason = "error"
        publisher.send(end_message(run))
    return run
