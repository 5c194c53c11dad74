"""The headless state behind the app: a tracked recording, a model, per-frame results.

:class:`Session` tracks the recording once with the estimator in the loop (the images are
processed once: detections, identities and measured deflections are cached), then every
model change re-runs only the estimator over the cached measurements, in a background
thread; the latest change wins (older runs stop early and their results are dropped). The
GUI reads :meth:`Session.frame_view`, :meth:`Session.point_series` and
:meth:`Session.marker_series`; everything here is testable without a browser.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from estimator import (FilterRun, MembraneConfig, MembraneEstimator, ModalBasis, ModelParams, deflection_series,
                       disk_mesh, modal_std, point_rows, run_filter, select_measurement)
from estimator.estimator import readout_index
from vision.recording import Recording

from .evaluation.metrics import ErrorStats, error_stats
from .pipeline import DEFAULT_SKIP_S, InputFacts, RunOptions, make_config, resolve_plan, run_recording

__all__ = ["Selection", "PanelMetrics", "SessionModel", "FrameView", "PointSeries", "MarkerSeries", "Session",
           "COLOR_BY", "ESTIMATES", "OCCLUSION_CODES"]

#: What the app colours by: the membrane's deflection or its standard deviation, or (``error``)
#: the held-out markers by their prediction's error against the truth (or, without truth, the
#: measurement); the membrane then shows its deflection. The truth is known at the markers only.
COLOR_BY = ("deflection", "std", "error")
#: What the membrane shows: the filter's estimate from the frames so far, or the RTS-smoothed one from all frames.
ESTIMATES = ("filtered", "smoothed")


@dataclass(frozen=True)
class Selection:
    """Which markers are measurement (collocation) points: ``n_measurement`` chosen at random
    with ``seed`` (None: the default, :func:`estimator.select_measurement`)."""

    n_measurement: int | None = None
    seed: int = 0


@dataclass(frozen=True)
class PanelMetrics:
    """The app panel's numbers: those of ``membrane evaluate`` (:func:`app.evaluation.evaluate`,
    the same call) on this run's results, after the start-up (``skip_s``), against ``reference``.

    ``held_out`` and ``measurement`` are the one-frame-ahead deflection errors (the paper's), and
    ``held_out_100ms`` the held-out error 0.1 s ahead; ``available_per_frame`` the
    measurements that entered the filter per frame; ``within_1sigma`` the fraction of held-out
    errors within one predicted standard deviation. ``held_out_3d`` (with truth) is what an
    evaluator comparing 3-D positions gets: the distance of each held-out marker's predicted
    position (its predicted deflection placed in the vision's membrane frame) from its true
    position, which also holds the frame's error and the marker's in-plane error.
    """

    reference: str
    skip_s: float
    held_out: ErrorStats
    measurement: ErrorStats
    held_out_100ms: ErrorStats
    available_per_frame: float
    within_1sigma: float | None = None
    held_out_3d: ErrorStats | None = None


@dataclass(frozen=True, eq=False)
class SessionModel:
    """A model installed in the session and everything computed from it.

    Attributes
    ----------
    model : ModelParams
    selection : Selection
        With ``n_measurement`` resolved to a number.
    config : MembraneConfig
    run : FilterRun
        The run over the cached measurements (with ``alpha_cov``).
    basis : ModalBasis
    mesh_psi : ndarray of shape (V, N_R)
        The read-out rows of the mesh vertices (:func:`estimator.point_rows`: the
        eigenfunctions, then the residual frame's ``[1, x / a, y / a]`` when the model has it).
    readout : ndarray of int
        The state indices those rows read (:func:`estimator.estimator.readout_index`).
    is_measurement : ndarray of bool, shape (n_markers,)
    metrics : PanelMetrics
    """

    model: ModelParams
    selection: Selection
    config: MembraneConfig
    run: FilterRun
    basis: ModalBasis
    mesh_psi: np.ndarray
    readout: np.ndarray
    is_measurement: np.ndarray
    metrics: PanelMetrics


@dataclass(frozen=True, eq=False)
class FrameView:
    """What the GUI shows for one frame (world frame, mm; n_markers markers, V mesh vertices).

    Attributes
    ----------
    k : int
    t : float
    mesh_vertices : ndarray of shape (V, 3)
        The reconstructed membrane.
    mesh_faces : ndarray of int, shape (T, 3)
    estimate : {'filtered', 'smoothed'}
        What the mesh shows: the filter's posterior (from frames up to k) or the RTS-smoothed
        estimate (from all frames).
    mesh_mean, mesh_std : ndarray of shape (V,)
        That deflection and its standard deviation at the vertices.
    color_by : str
        What ``mesh_values`` is (one of :data:`COLOR_BY`).
    mesh_values : ndarray of shape (V,)
        The values to colour the mesh by (the deflection, also for ``error``).
    measured : ndarray of shape (n_markers, 3)
        Measured marker positions, NaN where not measured.
    predicted, posterior : ndarray of shape (n_markers, 3)
        The prior (prediction before this frame's update) and the posterior.
    truth : ndarray of shape (n_markers, 3) or None
        True positions when known.
    is_measurement : ndarray of bool, shape (n_markers,)
    rejected : ndarray of bool, shape (n_markers,)
        Rejected by the tracking gates or the filter's gate.
    """

    k: int
    t: float
    estimate: str
    mesh_vertices: np.ndarray
    mesh_faces: np.ndarray
    mesh_mean: np.ndarray
    mesh_std: np.ndarray
    color_by: str
    mesh_values: np.ndarray
    measured: np.ndarray
    predicted: np.ndarray
    posterior: np.ndarray
    truth: np.ndarray | None
    is_measurement: np.ndarray
    rejected: np.ndarray


@dataclass(frozen=True, eq=False)
class PointSeries:
    """Posterior deflection over time at a membrane point: ``t``, ``mean``, ``std``, each (F,)."""

    t: np.ndarray
    mean: np.ndarray
    std: np.ndarray


@dataclass(frozen=True, eq=False)
class MarkerSeries:
    """One marker over time, each (F,): measured (NaN where missing), prior, posterior, truth (or
    None), smoothed (or None until the smoothed estimate has been computed), the prior's std."""

    t: np.ndarray
    measured: np.ndarray
    prior: np.ndarray
    posterior: np.ndarray
    truth: np.ndarray | None
    smoothed: np.ndarray | None = None
    prior_std: np.ndarray | None = None


#: What the deflection plot can show of a marker (:meth:`Session.marker_coordinate_series`).
COORDINATES = ("deflection", "x", "y", "z")

#: The occlusion timeline's codes (:meth:`Session.occlusion_states`).
OCCLUSION_CODES = ("measured", "not measured", "rejected", "held out", "hidden but measured")


class Session:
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
        self.last_fit = None
        self.previous_model: ModelParams | None = None
        self.pending_fit = None                        # a fit that predicted worse: shown, not applied
        self.pending_previous: ModelParams | None = None
        self.fit_comparison: tuple | None = None       # held-out error one frame ahead before / after the last fit
        self.source = Path(recording)
        self.truth_deflection = None
        self.truth_positions = None
        self.truth_visible = None                # (F, n_markers): wholly visible in both cameras (truth)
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
                            progress=progress, log=log)
        self.calibration, self.markers = run.calibration, run.markers
        # the measurements in the rim frame they were measured in (the results report a moved one,
        # app.pipeline.reported_frame, which the session's own results move to in the same way)
        self.frame = run.tracks.frame
        self.t = run.results.t
        self.positions = run.tracks.position_mm                        # (F, n_markers, 3)
        self.measured = self.frame.to_membrane(self.positions)[1]     # (F, n_markers) the cached measurements
        self.frame_tracks = run.frame_tracks
        self.tracking_rejected = run.results.tracking_rejected
        self.xy = run.markers.xy_mm
        if rec.truth is not None:
            from vision.accuracy import match_markers_to_truth

            ids = match_markers_to_truth(self.frame, self.xy, rec.truth)
            if np.all(ids >= 0) and rec.truth.t.shape == self.t.shape:
                self.truth_positions = rec.truth.position_mm[:, ids]               # (F, n_markers, 3)
                self.truth_deflection = self.frame.to_membrane(self.truth_positions)[1]
                self.truth_visible = (rec.truth.visible_left & rec.truth.visible_right)[:, ids]
        return model

    def _open_tracks(self, model):
        """A tracks file (the spec's): its markers' 3-D positions are the measurements, in its membrane
        frame, or, without one, in a plane fitted through the markers (``membrane run``'s rule)."""
        from formats import load_tracks

        from .pipeline import marker_geometry

        tracks = load_tracks(self.source)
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
    def selection(self) -> Selection:
        return self.current.selection

    def validate(self, model: ModelParams, selection: Selection) -> tuple[MembraneConfig, Selection]:
        """The config for ``model`` and ``selection`` (resolved); a ValueError naming the problem
        when they are invalid."""
        if not isinstance(model, ModelParams):
            raise ValueError(f"expected ModelParams, got {type(model).__name__}")
        meas = select_measurement(self.n_markers, n_measurement=selection.n_measurement, seed=selection.seed)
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
        (:func:`estimator.identify.fit`, on the same latest-wins generations as
        :meth:`set_model`: a model change during the fit stops it), then install the fitted
        model. The model before it is kept for :meth:`undo_fit`; :attr:`fit_status` says how
        far it is, :attr:`last_fit` holds the result. The fit runs at fixed fundamentals
        (started at the run's median cardiac frequency) and the model keeps its frequency mode.
        Returns the generation."""
        from estimator.identify import fit as ml_fit

        model, selection = self.model, self.selection
        cfg, _ = self.validate(model, selection)
        with self._lock:
            self._generation += 1
            gen = self._generation
        self.busy, self.progress = True, 0.0
        self.fit_status = "fitting ..."
        omega_hz = self.current.run.omega_hz
        start = model.replace(frequency="fixed", acquire_s=None)
        if omega_hz is not None and np.isfinite(omega_hz[:, 0]).any():
            start = start.replace(omega=2 * np.pi * float(np.nanmedian(omega_hz[:, 0])))
        meas = cfg.measurement
        budget = 16 + 2 * max_evaluations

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
                fitted = res.params.replace(frequency=model.frequency, acquire_s=None)
                out = self._compute(fitted, selection, gen)
                if out is not None:
                    self.last_fit = res
                    before, after = _held_out_mean(self.current), _held_out_mean(out)
                    self.fit_comparison = (before, after)
                    values = ", ".join(f"{k} = {v:.4g}" for k, v in res.values.items())
                    compare = (f"held-out markers one frame ahead: {_mm(before)} before, {_mm(after)} after"
                               if before is not None and after is not None else "no held-out markers to compare on")
                    if before is not None and after is not None and after > before:
                        # a fit that predicts worse than its start is shown, not applied
                        self.pending_fit, self.pending_previous = out, model
                        self.fit_status = (f"**not applied:** the fit ({objective}) predicts worse than the model "
                                           f"it started from ({compare}); 'Apply the fit anyway' applies it. "
                                           f"Fitted: {values}")
                        out = None                     # published below as no new model
                    else:
                        self.previous_model = model
                        self.pending_fit = None
                        self.fit_status = (f"fitted in {res.seconds:.1f} s ({res.n_evaluations} evaluations, "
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
        import json

        from formats import write_text_atomic

        with self._lock:
            cur = self.current
        m = cur.model
        held = cur.metrics.held_out
        doc = {"params": m.to_dict(),
               "source": "membrane app", "input": str(self.source),
               "geometry": {"radius_mm": cur.config.radius_mm, "measurement_markers": list(cur.config.measurement)},
               "held_out_one_frame_mm": {"mean": _finite_or_none(held.mean), "max": _finite_or_none(held.max)}}
        return write_text_atomic(Path(path), json.dumps(doc, indent=2) + "\n")

    # ------------------------------------------------------------------- reading
    def _metrics(self, run: FilterRun, is_meas: np.ndarray) -> PanelMetrics:
        """``membrane evaluate``'s numbers for this run (the same function on the same results),
        with the start-up shortened on a short recording (``skip_s``, shown in the panel)."""
        from .evaluation import evaluate
        from .pipeline import assemble_results

        skip = min(DEFAULT_SKIP_S, 0.3 * (self.t[-1] - self.t[0]))
        results = assemble_results(run, self.frame, self.xy, self.measured)
        truth = self.recording.truth if self.truth_deflection is not None else None
        ev = evaluate(results, truth, horizons=(float(run.horizons_s[0]),), skip_s=skip, baselines=False, methods=())
        rows, held = ev.rows, ~is_meas
        d100 = error_stats(run.ahead_mm[0], ev.reference_mm, held, rows)
        h3d = None
        if truth is not None:
            from vision.accuracy import match_markers_to_truth

            ids = match_markers_to_truth(self.frame, self.xy, truth)
            pred = self.frame.to_world(np.broadcast_to(self.xy, run.prior_mm.shape + (2,)), run.prior_mm)
            dist = np.linalg.norm(pred - truth.position_mm[:, ids], axis=2)
            h3d = error_stats(dist, np.zeros_like(dist), held, rows)
        cov = ev.calibration["prior_held_out"].within_1sigma
        return PanelMetrics(reference=ev.reference, skip_s=float(skip), held_out=ev.paper_table["prior_held_out"],
                            measurement=ev.paper_table["prior_measurement"], held_out_100ms=d100,
                            available_per_frame=ev.available_per_frame, within_1sigma=cov, held_out_3d=h3d)

    def smoothed(self, *, wait: bool = True):
        """The RTS-smoothed estimate of the current model (:func:`estimator.smoother.smooth`),
        computed once per model: with ``wait`` False, None until it is ready (it is computed in
        the background and :attr:`listeners` hear ``(generation, None)``). A ValueError when
        the model cannot be smoothed (the setpoint method)."""
        from estimator.smoother import smooth

        with self._lock:
            cur, gen = self.current, self._generation
        if cur.config.method != "augmented":
            raise ValueError("only the augmented method can be smoothed (the setpoint method's excitation is not a "
                             "state of the filter)")
        hit = self._smoothed.get(id(cur))
        if hit is not None and hit[0] is cur:
            return hit[1]

        def work():
            out = smooth(cur.config, self.t, self.measured, keep_alpha_cov=True,
                         should_stop=lambda: self.current is not cur)
            if out is not None:
                with self._lock:
                    self._smoothed = {id(cur): (cur, out)}
                if not wait:
                    for fn in list(self.listeners):
                        fn(gen, None)
            return out

        if wait:
            return work()
        threading.Thread(target=work, daemon=True, name="membrane-smooth").start()
        return None

    def frame_view(self, k: int, *, color_by: str = "deflection", estimate: str = "filtered") -> FrameView:
        """Everything the GUI draws for frame ``k`` (clamped to the recording); ``estimate``
        'smoothed' shows the smoothed membrane when it has been computed (:meth:`smoothed`),
        else the filtered one."""
        if color_by not in COLOR_BY:
            raise ValueError(f"color_by must be one of {COLOR_BY}, got {color_by!r}")
        if estimate not in ESTIMATES:
            raise ValueError(f"estimate must be one of {ESTIMATES}, got {estimate!r}")
        k = int(np.clip(k, 0, self.n_frames - 1))
        with self._lock:
            cur = self.current
            hit = self._smoothed.get(id(cur))
        run, psi = cur.run, cur.mesh_psi
        sm = hit[1] if (estimate == "smoothed" and hit is not None and hit[0] is cur) else None
        if sm is None:
            estimate = "filtered"
            mean = psi @ run.states[k, cur.readout]
            std = modal_std(psi, run.alpha_cov[k])
        else:
            mean = psi @ sm.states[k, cur.readout]
            std = modal_std(psi, sm.alpha_cov[k])
        fr = self.frame
        truth = None if self.truth_deflection is None else fr.to_world(self.xy, self.truth_deflection[k])
        rejected = run.rejected[k] if self.tracking_rejected is None else self.tracking_rejected[k] | run.rejected[k]
        return FrameView(
            k=k, t=float(self.t[k]), estimate=estimate, mesh_vertices=fr.to_world(self.mesh_xy, mean), mesh_faces=self.mesh_faces,
            mesh_mean=mean, mesh_std=std, color_by=color_by, mesh_values=std if color_by == "std" else mean,
            measured=self.positions[k], predicted=fr.to_world(self.xy, run.prior_mm[k]),
            posterior=fr.to_world(self.xy, run.posterior_mm[k]), truth=truth, is_measurement=cur.is_measurement,
            rejected=rejected,
        )

    def point_series(self, xy_mm) -> PointSeries:
        """Deflection over time at any membrane point: posterior mean and std, from the states."""
        with self._lock:
            cur = self.current
        x, y = float(xy_mm[0]), float(xy_mm[1])
        r = min(math.hypot(x, y), self.frame.radius_mm)
        psi = cur.basis.values([r], [math.atan2(y, x)])
        rows = point_rows(cur.config, psi, np.array([[x, y]]))
        mean, std = deflection_series(cur.run, rows)
        return PointSeries(self.t, mean[:, 0], None if std is None else std[:, 0])

    def occlusion_states(self) -> np.ndarray:
        """The occlusion timeline, (F, n_markers) int8 codes :data:`OCCLUSION_CODES`: measured and
        used, not measured (hidden, out of view, missed), rejected (by the tracker's gates or
        the filter's), a held-out marker measured (not used: it scores the predictions), and,
        with truth, a marker measured although the truth says it is not wholly visible."""
        with self._lock:
            cur = self.current
        measured = np.isfinite(self.measured)
        code = np.where(measured, 0, 1).astype(np.int8)
        code[measured & ~cur.is_measurement[None, :]] = 3
        rejected = cur.run.rejected if self.tracking_rejected is None else cur.run.rejected | self.tracking_rejected
        code[rejected] = 2
        if self.truth_visible is not None:
            code[measured & ~self.truth_visible] = 4
        return code

    def occlusion_stats(self) -> list[dict]:
        """Per marker: the fraction of frames measured, how many occlusions (runs of frames not
        measured), the longest in seconds, rejections, and (with truth) measurements of it
        while hidden."""
        code = self.occlusion_states()
        dt = float(np.median(np.diff(self.t))) if self.t.size > 1 else 0.0
        out = []
        for m in range(self.n_markers):
            gone = (code[:, m] == 1) | (code[:, m] == 2)
            edges = np.diff(np.concatenate([[0], gone.astype(np.int8), [0]]))
            starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
            out.append(dict(marker=m, measured=float((~gone).mean()), occlusions=int(starts.size),
                            longest_s=float(((stops - starts).max() if starts.size else 0) * dt),
                            rejected=int((code[:, m] == 2).sum()), hidden_measured=int((code[:, m] == 4).sum())))
        return out

    def next_occlusion(self, k: int, direction: int = 1, marker: int | None = None) -> int | None:
        """The next (``direction`` 1) or previous (-1) frame after/before ``k`` at which a marker
        (``marker``, or any) stops being measured; None when there is none."""
        code = self.occlusion_states()
        gone = (code == 1) | (code == 2)
        if marker is not None:
            gone = gone[:, [int(marker)]]
        start = np.flatnonzero((gone[1:] & ~gone[:-1]).any(axis=1)) + 1
        if direction > 0:
            later = start[start > k]
            return int(later[0]) if later.size else None
        earlier = start[start < k]
        return int(earlier[-1]) if earlier.size else None

    def marker_series(self, m: int) -> MarkerSeries:
        """Measured, prior, posterior and (when known) true deflection of marker ``m``."""
        if not 0 <= m < self.n_markers:
            raise ValueError(f"marker {m} does not exist (markers are 0..{self.n_markers - 1})")
        with self._lock:
            cur = self.current
            hit = self._smoothed.get(id(cur))
        run = cur.run
        truth = None if self.truth_deflection is None else self.truth_deflection[:, m]
        sm = hit[1].mean_mm[:, m] if (hit is not None and hit[0] is cur) else None
        return MarkerSeries(self.t, self.measured[:, m], run.prior_mm[:, m], run.posterior_mm[:, m], truth, sm,
                            run.prior_std_mm[:, m])

    def marker_coordinate_series(self, m: int, coordinate: str = "deflection") -> MarkerSeries:
        """:meth:`marker_series` in one coordinate: ``deflection`` (along the normal, from the rim
        plane), or ``x``, ``y``, ``z`` of the world (left camera) frame, mm. In world coordinates
        the measured and true values are the 3-D positions (their lateral motion included); the
        model's are its predicted positions, the rest point moved along the normal (the membrane
        model has no in-plane motion), whose standard deviation is the normal's share of the
        deflection's."""
        d = self.marker_series(m)
        if self._axis(coordinate) is None:
            return d
        c = self._axis(coordinate)

        def world(u):
            return None if u is None else self.model_coordinate(m, u, coordinate)

        truth = None if self.truth_positions is None else self.truth_positions[:, m, c]
        return MarkerSeries(d.t, self.positions[:, m, c], world(d.prior), world(d.posterior), truth,
                            world(d.smoothed), None if d.prior_std is None else abs(self.frame.normal[c]) * d.prior_std)

    def model_coordinate(self, m: int, u, coordinate: str):
        """A deflection ``u`` of marker ``m`` (a model's: along the normal from the rest point) in
        ``coordinate`` (:data:`COORDINATES`): itself, or the world x, y or z of that point."""
        c = self._axis(coordinate)
        if c is None:
            return u
        return self.frame.to_world(self.xy[m])[c] + self.frame.normal[c] * np.asarray(u, float)

    @staticmethod
    def _axis(coordinate: str) -> int | None:
        """The world axis of ``coordinate`` (None for the deflection); a ValueError for others."""
        if coordinate not in COORDINATES:
            raise ValueError(f"coordinate must be one of {COORDINATES}, got {coordinate!r}")
        return None if coordinate == "deflection" else "xyz".index(coordinate)

    def membrane_point(self, ray_origin, ray_direction) -> np.ndarray | None:
        """Membrane ``(x, y)`` where a ray (world, mm) meets the rim plane, or None outside."""
        o = np.asarray(ray_origin, float)
        dvec = np.asarray(ray_direction, float)
        n = self.frame.normal
        denom = dvec @ n
        if abs(denom) < 1e-9:
            return None
        s = ((self.frame.center_mm - o) @ n) / denom
        xy, _ = self.frame.to_membrane(o + s * dvec)
        return xy if np.hypot(*xy) <= self.frame.radius_mm else None


def _finite_or_none(v) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


def _held_out_mean(model) -> float | None:
    """Mean error one frame ahead at the held-out markers of a session model (None without any)."""
    try:
        v = model.metrics.held_out.mean
    except AttributeError:
        return None
    return None if v is None else float(v)


def _mm(v) -> str:
    return "n/a" if v is None else f"{v:.3f} mm"
