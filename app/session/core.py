"""The headless state behind the app: a tracked recording, a model, per-frame results.

:class:`Session` tracks the recording once with the estimator in the loop (the images are
processed once: detections, identities and measured deflections are cached), then every
model change re-runs only the estimator over the cached measurements, in a background
thread; the latest change wins (older runs stop early and their results are dropped). The
GUI reads :meth:`Session.frame_view`, :meth:`Session.point_series` and
:meth:`Session.marker_series`; everything here is testable without a browser.
"""

from __future__ import annotations

import threading
from dataclasses import replace
from pathlib import Path

import numpy as np

from estimator import (
    MembraneConfig,
    MembraneEstimator,
    ModalBasis,
    ModelParams,
    disk_mesh,
    point_rows,
    run_filter,
    select_measurement,
)
from estimator.filter.estimator import readout_index
from estimator.fit.identify import fit as ml_fit
from formats import load_tracks, strict_json, write_text_atomic
from vision.recording import Recording

from ..evaluation.stats import marker_truth
from ..pipeline.geometry import make_config, marker_geometry, seen_markers
from ..pipeline.plan import DEFAULT_HORIZONS_S, InputFacts, RunOptions, after_fit, for_fit, resolve_plan
from ..pipeline.run import run_recording
from .reading import ReadingMixin
from .views import Selection, SessionModel, finite_or_none, held_out_mean, mm_text


class Session(ReadingMixin):
    """A recording and its cached tracking, or a tracks file; and the current model's results.

    Parameters
    ----------
    recording : path
        A recording directory (its images are tracked once, with the estimator in the loop) or a
        tracks file (the spec's: 3-D positions only, no images).
    model : ModelParams, optional
        Default: the preset, with the frequency of the recording's ``excitation_hz`` hint (of a
        tracks file: found in its measurements).
    selection : Selection
    log : callable
    progress : callable(done, total), optional
        Progress of the initial tracking.
    mesh : (n_rings, n_sectors)
    """

    def __init__(self, recording, model: ModelParams | None = None, selection: Selection = Selection(), *,
                 log=print, progress=None, mesh=(12, 48)):
        self._lock = threading.RLock()
        self._generation = 0
        self.log = log
        self.busy = False
        self.progress = 0.0
        self.last_error: str | None = None
        self.listeners: list = []
        self.fit_status = ""
        self._smoothed: dict = {}                      # id(SessionModel) -> (that SessionModel, Smoothed)
        self._scale_cache = None                       # (SessionModel, its run's prior-sigma factor)
        self.last_fit = None
        self.previous_model: ModelParams | None = None
        self.pending_fit = None                        # a fit that predicted worse: shown, not applied
        self.pending_previous: ModelParams | None = None
        self.fit_comparison: tuple | None = None       # held-out error one frame ahead before / after the last fit
        self.source = Path(recording)
        self.truth_deflection = None
        self.truth_positions = None
        self.truth_visible = None                # (F, n_markers): wholly visible in both cameras (truth)
        self.poi = None                          # (n_markers,) bool: the points of interest (first)
        if self.source.is_dir():
            model = self._open_recording(model, selection, progress)
        else:
            model = self._open_tracks(model)
        self.mesh_xy, self.mesh_faces = disk_mesh(self.frame.radius_mm, *mesh)
        self.current: SessionModel = self._compute(model, selection, None)

    @property
    def name(self) -> str:
        """The input's name: a recording folder's, or a tracks file's without its extension."""
        return self.source.name if self.source.is_dir() else self.source.stem

    @property
    def has_images(self) -> bool:
        """True for a recording (images, calibration, tracking), False for a tracks file."""
        return self.recording is not None

    @property
    def fps(self) -> float:
        """The recording's frame rate, or a tracks file's median rate."""
        if self.recording is not None:
            return float(self.recording.fps)
        dt = np.diff(self.t)
        return float(1.0 / np.median(dt)) if dt.size and np.median(dt) > 0 else 1.0

    def _open_recording(self, model, selection, progress):
        self.recording = rec = Recording(self.source)
        log = self.log
        if model is None:
            model = resolve_plan(RunOptions(), InputFacts.of_recording(rec), log=log).model
        run = run_recording(rec, model, n_measurement=selection.n_measurement, seed=selection.seed,
                            horizons_s=DEFAULT_HORIZONS_S, progress=progress, log=log)
        self.calibration, self.markers = run.calibration, run.markers
        # the measurements in the rim frame they were measured in (the results report a moved one,
        # app.pipeline.reported_frame, which the session's own results move to in the same way)
        self.frame = run.tracks.frame
        self.t = run.results.t
        self.positions = run.tracks.position_mm                        # (F, n_markers, 3)
        self.measured = self.frame.to_membrane(self.positions)[1]     # (F, n_markers) the cached measurements
        self.frame_tracks = run.frame_tracks
        self.tracking_rejected = run.results.tracking_rejected
        self.xy = np.asarray(run.tracks.extra["marker_rest_xy_mm"], float)   # points of interest first
        self.poi = np.asarray(run.results.extra.get("is_point_of_interest", np.zeros(self.xy.shape[0], bool)), bool)
        if rec.truth is not None and rec.truth.t.shape == self.t.shape:
            ids, pos, u = marker_truth(self.frame, self.xy, rec.truth, points_of_interest=self.poi)
            # a markerless recording's truth is at its points of interest only (NaN at the texture points)
            scored = self.poi if (self.poi.any() and (ids[~self.poi] < 0).all()) else np.ones(ids.size, bool)
            if np.all(ids[scored] >= 0):
                self.truth_positions, self.truth_deflection = pos, u                # (F, n_markers, 3), (F, n_markers)
                visible = np.ones((self.t.size, ids.size), bool)
                visible[:, ids >= 0] = (rec.truth.visible_left & rec.truth.visible_right)[:, ids[ids >= 0]]
                self.truth_visible = visible
        return model

    def _open_tracks(self, model):
        """A tracks file (the spec's): its markers' 3-D positions are the measurements, in its membrane
        frame, or, without one, in a plane fitted through the markers (``membrane run``'s rule)."""
        tracks = seen_markers(load_tracks(self.source), source=self.source, log=self.log)
        geo = marker_geometry(tracks)
        if model is None:
            model = resolve_plan(RunOptions(), InputFacts.of_tracks(tracks, geo), log=self.log).model
        self.recording = None
        self.calibration = self.markers = None
        self.frame = geo.frame_for(model)
        self.t = np.asarray(tracks.t, float)
        self.measured = geo.measured_mm
        self.positions = tracks.position_mm
        self.frame_tracks = None
        self.tracking_rejected = None
        self.xy = geo.xy_mm
        self.poi = np.asarray(tracks.extra.get("is_point_of_interest", np.zeros(self.xy.shape[0], bool)), bool)
        return model

    # --------------------------------------------------------------------- model
    @property
    def n_frames(self) -> int:
        return self.t.size

    @property
    def n_markers(self) -> int:
        return self.xy.shape[0]

    @property
    def model(self) -> ModelParams:
        return self.current.model

    @property
    def generation(self) -> int:
        """The number of the latest model change, fit or undo asked for (its run may be in progress)."""
        return self._generation

    @property
    def selection(self) -> Selection:
        return self.current.selection

    def validate(self, model: ModelParams, selection: Selection) -> tuple[MembraneConfig, Selection]:
        """The config for ``model`` and ``selection`` (resolved); a ValueError naming the problem
        when they are invalid."""
        if not isinstance(model, ModelParams):
            raise ValueError(f"expected ModelParams, got {type(model).__name__}")
        pool = np.flatnonzero(~self.poi)             # points of interest are predicted, never measurements
        n = selection.n_measurement
        if n is None and self.poi.any():            # a textured surface's run: every texture point measured
            n = pool.size
        meas = tuple(int(pool[i]) for i in select_measurement(pool.size, n_measurement=n, seed=selection.seed))
        cfg = make_config(self.xy, self.frame, meas, model.model())
        MembraneEstimator(cfg)  # builds the collocation system: a degenerate arrangement is an error here
        return cfg, replace(selection, n_measurement=len(meas))

    def _compute(self, model: ModelParams, selection: Selection, generation: int | None) -> SessionModel | None:
        cfg, selection = self.validate(model, selection)

        def stop():
            return generation is not None and generation != self._generation

        def prog(done, total):
            self.progress = done / max(total, 1)

        run = run_filter(cfg, self.t, self.measured, horizons_s=(0.1,), keep_covariance=True, should_stop=stop,
                         progress=prog)
        if run is None:
            return None
        basis = ModalBasis(cfg.M, cfg.N, cfg.radius_mm)
        r = np.hypot(self.mesh_xy[:, 0], self.mesh_xy[:, 1])
        is_meas = np.isin(np.arange(self.n_markers), cfg.measurement)
        return SessionModel(model=model.model(), selection=selection, config=cfg, run=run, basis=basis,
                            mesh_psi=point_rows(cfg, basis.values(r, np.arctan2(self.mesh_xy[:, 1], self.mesh_xy[:, 0])),
                                                self.mesh_xy),
                            readout=readout_index(cfg, run.states.shape[1]),
                            is_measurement=is_meas, metrics=self._metrics(run, is_meas))

    def set_model(self, model: ModelParams, selection: Selection | None = None, *, wait: bool = False) -> int:
        """Validate (raising ValueError, the current model kept) and re-run in the background.

        Returns the generation number of the run; :attr:`listeners` are called as
        ``fn(generation, error)`` when its results are installed (``error`` None) or when it
        failed (``error`` the message; the last valid model stays). The latest call wins.
        """
        selection = self.selection if selection is None else selection
        self.validate(model, selection)
        with self._lock:
            self._generation += 1
            gen = self._generation
        self.busy = True
        self.progress = 0.0

        def work():
            error = None
            try:
                out = self._compute(model, selection, gen)
            except Exception as e:  # reported to the GUI, the last valid model kept
                out, error = None, f"{type(e).__name__}: {e}"
                self.last_error = error
            if out is not None or error is not None:     # (None, None): stopped for a newer change
                self._publish(gen, out, error)

        th = threading.Thread(target=work, daemon=True, name=f"membrane-rerun-{gen}")
        th.start()
        if wait:
            th.join()
        return gen

    def fit(self, *, free=None, train_until: float | None = None, objective: str = "innovations",
            max_evaluations: int = 150, wait: bool = False) -> int:
        """Fit the current model's parameters to the cached measurements in the background
        (:func:`estimator.fit.identify.fit`, on the same latest-wins generations as
        :meth:`set_model`: a model change during the fit stops it), then install the fitted
        model. The model before it is kept for :meth:`undo_fit`; :attr:`fit_status` says how
        far it is, :attr:`last_fit` holds the result. The fit runs at fixed fundamentals
        (started at the run's median cardiac frequency) and the model keeps its frequency mode.
        The held-out-markers objective needs more than N_EF measurement markers; with fewer the
        innovations are fitted, and :attr:`fit_status` says so. Returns the generation."""
        model, selection = self.model, self.selection
        cfg, _ = self.validate(model, selection)
        with self._lock:
            self._generation += 1
            gen = self._generation
        self.busy, self.progress = True, 0.0
        self.fit_status = "fitting ..."
        start = for_fit(model, self.current.run.omega_hz)
        meas = cfg.measurement
        budget = 16 + 2 * max_evaluations
        note = ""
        if objective == "held-out-markers" and len(meas) - 1 < cfg.n_ef:
            # (estimator.fit.identify.marker_folds): the markers left in cannot carry the model
            objective = "innovations"
            note = (f"held-out markers needs more than N_EF = {cfg.n_ef} measurement markers (there are {len(meas)}): "
                    "the innovations were fitted instead. ")

        def build(m):
            return make_config(self.xy, self.frame, meas, m.model())

        def prog(n, best):
            self.progress = min(n / budget, 0.99)
            self.fit_status = f"fitting: {n} evaluations, best {'log L' if objective == 'innovations' else 'score'} {best:.1f}"

        def work():
            error = out = None
            try:
                res = ml_fit(start, build, self.t, self.measured, free=free, train_until=train_until,
                             objective=objective, n_design=8, n_local=1, max_evaluations=max_evaluations,
                             progress=prog, should_stop=lambda: gen != self._generation)
                if gen != self._generation:
                    return                                 # a newer change has taken over
                fitted = after_fit(res.params, model)
                out = self._compute(fitted, selection, gen)
                if out is not None:
                    self.last_fit = res
                    before, after = held_out_mean(self.current), held_out_mean(out)
                    self.fit_comparison = (before, after)
                    values = ", ".join(f"{k} = {v:.4g}" for k, v in res.values.items())
                    compare = (f"held-out markers one frame ahead: {mm_text(before)} before, {mm_text(after)} after"
                               if before is not None and after is not None else "no held-out markers to compare on")
                    if before is not None and after is not None and after > before:
                        # a fit that predicts worse than its start is shown, not applied
                        self.pending_fit, self.pending_previous = out, model
                        self.fit_status = note + (f"**not applied:** the fit ({objective}) predicts worse than the model "
                                           f"it started from ({compare}); 'Apply the fit anyway' applies it. "
                                           f"Fitted: {values}")
                        out = None                     # published below as no new model
                    else:
                        self.previous_model = model
                        self.pending_fit = None
                        self.fit_status = note + (f"fitted in {res.seconds:.1f} s ({res.n_evaluations} evaluations, "
                                           f"objective {objective}): {values}; {compare}")
            except Exception as e:  # reported to the GUI, the last valid model kept
                error = f"{type(e).__name__}: {e}"
                self.last_error = error
                self.fit_status = f"the fit failed: {error}"
            self._publish(gen, out, error)

        th = threading.Thread(target=work, daemon=True, name=f"membrane-fit-{gen}")
        th.start()
        if wait:
            th.join()
        return gen

    def _publish(self, gen: int, out: SessionModel | None, error: str | None) -> None:
        """The end of background work ``gen`` (a re-run or a fit): install its model, if any,
        and tell the listeners; nothing when a newer change has taken over meanwhile."""
        if gen != self._generation:
            return
        if out is not None:
            with self._lock:
                self.current = out
        self.busy = False
        self.progress = 1.0
        for fn in list(self.listeners):
            fn(gen, error)

    def apply_pending_fit(self) -> bool:
        """Install the last fit that was not applied because it predicted worse (False when none)."""
        out, prev = getattr(self, "pending_fit", None), getattr(self, "pending_previous", None)
        if out is None:
            return False
        with self._lock:
            self._generation += 1
            gen = self._generation
        self.pending_fit = None
        self.previous_model = prev
        self.fit_status = "the fit was applied (it predicts held-out markers worse than the model before it)"
        self._publish(gen, out, None)
        return True

    def undo_fit(self) -> int | None:
        """Back to the model before the last fit (None when there was none)."""
        if self.previous_model is None:
            return None
        model, self.previous_model = self.previous_model, None
        return self.set_model(model)

    def replace_model(self, **changes) -> int:
        """:meth:`set_model` with some model parameters changed (a change of method goes through
        :meth:`estimator.ModelParams.with_method`)."""
        model = self.model
        if "method" in changes:
            model = model.with_method(changes.pop("method"))
        return self.set_model(model.replace(**changes))

    def save_model(self, path) -> Path:
        """Write the current model as a parameters file (what ``membrane fit --params-out`` writes
        under ``"params"``, which ``membrane run --params`` reads), atomically; returns the path."""
        with self._lock:
            cur = self.current
        m = cur.model
        held = cur.metrics.held_out
        doc = {"params": m.to_dict(),
               "source": "membrane app", "input": str(self.source),
               "geometry": {"radius_mm": cur.config.radius_mm, "measurement_markers": list(cur.config.measurement)},
               "held_out_one_frame_mm": {"mean": finite_or_none(held.mean), "max": finite_or_none(held.max)}}
        return write_text_atomic(Path(path), strict_json(doc, indent=2) + "\n")

    # ------------------------------------------------------------------- reading


