"""The headless state behind the app: a tracked recording, a model, per-frame results.

:class:`Session` tracks the recording once with the estimator in the loop (the images are
processed once: detections, identities and measured deflections are cached), then every
model change re-runs only the estimator over the cached measurements, in a background
thread; the latest change wins (older runs stop early and their results are dropped). The
GUI reads :meth:`frame_view` and :meth:`point_series`; everything here is testable without
a browser.
"""

from __future__ import annotations

import math
import threading
from dataclasses import asdict, dataclass, replace

import numpy as np

from estimator import METHODS, MembraneEstimator, ModalBasis, disk_mesh
from vision.recording import Recording

from .pipeline import make_config, run_estimator, run_recording, select_measurement

__all__ = ["ModelParams", "Session", "FrameView"]


@dataclass(frozen=True)
class ModelParams:
    """Everything the user can tune in the app (units as in :class:`estimator.MembraneConfig`)."""

    M: int = 3
    N: int = 3
    mu: float = 950.0
    d: float = 0.1
    rho: float = 0.08
    omega_hz: float | None = None   # None: the recording's excitation_hz hint, else the preset's 0.653
    n_tp: int = 5
    n_te: int = 1
    sigma_w: float = 0.5
    sigma_v_mm: float = 0.3
    sigma_theta: float = 0.5
    method: str = "augmented"
    n_measurement: int = 30
    seed: int = 0

    def config_kwargs(self) -> dict:
        d = asdict(self)
        d.pop("n_measurement")
        d.pop("seed")
        hz = d.pop("omega_hz")
        d["omega"] = None if hz is None else 2 * math.pi * hz
        return d


@dataclass(frozen=True, eq=False)
class FrameView:
    """What the GUI shows for one frame (world frame, mm)."""

    k: int
    t: float
    mesh_vertices: np.ndarray      # (V, 3) the reconstructed membrane
    mesh_faces: np.ndarray         # (T, 3)
    mesh_mean: np.ndarray          # (V,) deflection
    mesh_std: np.ndarray           # (V,)
    measured: np.ndarray           # (M, 3) measured marker positions, NaN where not measured
    predicted: np.ndarray          # (M, 3) prior (prediction before this frame's update)
    posterior: np.ndarray          # (M, 3)
    truth: np.ndarray | None       # (M, 3) true positions when known
    is_measurement: np.ndarray     # (M,) bool
    rejected: np.ndarray           # (M,) rejected by tracking gates or the filter's gate


class Session:
    """A recording, its cached tracking, and the current model's results.

    Parameters
    ----------
    recording : path
    params : ModelParams
    log : callable
    """

    def __init__(self, recording, params: ModelParams = ModelParams(), *, log=print, progress=None, mesh=(12, 48)):
        self.recording = Recording(recording)
        self._lock = threading.RLock()
        self._generation = 0
        self.log = log
        self.busy = False
        self.progress = 0.0
        self.last_error: str | None = None
        self.listeners: list = []
        rec = self.recording
        if params.omega_hz is None:
            hint = rec.meta.get("excitation_hz")
            params = replace(params, omega_hz=float(hint) if isinstance(hint, (int, float)) and hint > 0 else 0.653)
        kw = params.config_kwargs()
        run = run_recording(rec, n_measurement=params.n_measurement, seed=params.seed, progress=progress, log=log, **kw)
        self.calibration, self.markers = run.calibration, run.markers
        self.frame = run.results.frame
        self.t = run.results.t
        self.measured = run.results.measured_mm                       # (F, M) the cached measurements
        self.positions = run.tracks.position_mm                        # (F, M, 3)
        self.frame_tracks = run.frame_tracks
        self.tracking_rejected = run.results.extra["tracking_rejected"]
        self.xy = run.results.marker_xy_mm
        self.truth_deflection = None
        if rec.truth is not None:
            from vision.accuracy import match_markers_to_truth

            ids = match_markers_to_truth(self.frame, self.xy, rec.truth)
            if np.all(ids >= 0) and rec.truth.t.shape == self.t.shape:
                self.truth_deflection = self.frame.to_membrane(rec.truth.position_mm[:, ids])[1]
        self.mesh_xy, self.mesh_faces = disk_mesh(self.frame.radius_mm, *mesh)
        if params.n_measurement > self.n_markers:  # a recording with fewer markers than asked for
            log(f"{params.n_measurement} measurement points asked for, the recording has {self.n_markers} markers: "
                f"using {self.n_markers - 1} and holding one out" if self.n_markers > 1 else "")
            params = replace(params, n_measurement=max(1, self.n_markers - 1))
        self.params = params
        self._install(self._compute(params, None))

    # --------------------------------------------------------------------- model
    @property
    def n_frames(self) -> int:
        return self.t.size

    @property
    def n_markers(self) -> int:
        return self.xy.shape[0]

    def validate(self, params: ModelParams):
        """The config for ``params``; a ValueError naming the problem when they are invalid."""
        if params.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {params.method!r}")
        if not 1 <= params.n_measurement <= self.n_markers:
            raise ValueError(f"measurement points: {params.n_measurement} is not between 1 and the "
                             f"{self.n_markers} markers")
        meas = select_measurement(self.n_markers, n_measurement=params.n_measurement, seed=params.seed)
        cfg = make_config(self.xy, self.frame, meas, **params.config_kwargs())
        MembraneEstimator(cfg)  # builds the collocation system: too few points is an error here
        return cfg

    def _compute(self, params: ModelParams, generation: int | None):
        cfg = self.validate(params)

        def stop():
            return generation is not None and generation != self._generation

        def prog(done, total):
            self.progress = done / max(total, 1)

        out = run_estimator(cfg, self.t, self.measured, horizons_s=(0.1,), keep_covariance=True,
                            should_stop=stop, progress=prog)
        if out is None:
            return None
        est = out.pop("estimator")
        out["config"] = cfg
        out["params"] = params
        out["basis"] = ModalBasis(cfg.M, cfg.N, cfg.radius_mm)
        r = np.hypot(self.mesh_xy[:, 0], self.mesh_xy[:, 1])
        out["mesh_psi"] = out["basis"].values(r, np.arctan2(self.mesh_xy[:, 1], self.mesh_xy[:, 0]))
        out["is_measurement"] = np.isin(np.arange(self.n_markers), cfg.measurement)
        out["n_ef"] = est.n_ef
        out["metrics"] = self._metrics(out)
        return out

    def _install(self, out) -> None:
        with self._lock:
            self.current = out
            self.params = out["params"]

    def set_params(self, params: ModelParams, *, wait: bool = False) -> int:
        """Validate (raising ValueError, the current model kept) and re-run in the background.

        Returns the generation number of the run; :attr:`listeners` are called as
        ``fn(generation, error)`` when its results are installed (``error`` None) or when it
        failed (``error`` the message; the last valid model stays). The latest call wins.
        """
        self.validate(params)
        with self._lock:
            self._generation += 1
            gen = self._generation
        self.busy = True
        self.progress = 0.0

        def work():
            error = None
            try:
                out = self._compute(params, gen)
            except Exception as e:  # reported to the GUI, the last valid model kept
                out, error = None, f"{type(e).__name__}: {e}"
                self.last_error = error
            if gen != self._generation:
                return  # a newer change has taken over
            if out is not None:
                self._install(out)
            if out is not None or error is not None:
                self.busy = False
                self.progress = 1.0
                for fn in list(self.listeners):
                    fn(gen, error)

        th = threading.Thread(target=work, daemon=True, name=f"membrane-rerun-{gen}")
        th.start()
        if wait:
            th.join()
        return gen

    def replace_params(self, **changes) -> int:
        return self.set_params(replace(self.params, **changes))

    # ------------------------------------------------------------------- reading
    def _metrics(self, out) -> dict:
        ref = self.truth_deflection if self.truth_deflection is not None else self.measured
        held = ~out["is_measurement"]
        rows = self.t >= self.t[0] + min(3.0, 0.3 * (self.t[-1] - self.t[0]))
        res = {"reference": "truth" if self.truth_deflection is not None else "measured"}
        for name, sel in (("held_out", held), ("measurement", ~held)):
            e = np.abs(out["prior_mm"][rows][:, sel] - ref[rows][:, sel])
            e = e[np.isfinite(e)]
            res[name] = {"mean": float(e.mean()) if e.size else None, "max": float(e.max()) if e.size else None}
        e = np.abs(out["ahead_mm"][0][rows][:, held] - ref[rows][:, held])
        e = e[np.isfinite(e)]
        res["held_out_100ms"] = float(e.mean()) if e.size else None
        res["available_per_frame"] = float(out["used"].sum(axis=1).mean())
        return res

    def frame_view(self, k: int, *, color_by: str = "mean") -> FrameView:
        """Everything the GUI draws for frame ``k``."""
        k = int(np.clip(k, 0, self.n_frames - 1))
        with self._lock:
            out = self.current
        n = out["n_ef"]
        alpha = out["states"][k, :n]
        psi = out["mesh_psi"]
        mean = psi @ alpha
        std = np.sqrt(np.maximum(np.einsum("ij,ij->i", psi @ out["alpha_cov"][k], psi), 0))
        fr = self.frame
        truth = None
        if self.truth_deflection is not None:
            truth = fr.to_world(self.xy, self.truth_deflection[k])
        return FrameView(
            k=k, t=float(self.t[k]), mesh_vertices=fr.to_world(self.mesh_xy, mean), mesh_faces=self.mesh_faces,
            mesh_mean=mean, mesh_std=std, measured=self.positions[k],
            predicted=fr.to_world(self.xy, out["prior_mm"][k]), posterior=fr.to_world(self.xy, out["posterior_mm"][k]),
            truth=truth, is_measurement=out["is_measurement"],
            rejected=self.tracking_rejected[k] | out["rejected"][k],
        )

    def point_series(self, xy_mm) -> dict:
        """Deflection over time at any membrane point: posterior mean and std, from the states."""
        with self._lock:
            out = self.current
        x, y = float(xy_mm[0]), float(xy_mm[1])
        r = min(math.hypot(x, y), self.frame.radius_mm)
        psi = out["basis"].values([r], [math.atan2(y, x)])[0]
        n = out["n_ef"]
        mean = out["states"][:, :n] @ psi
        std = np.sqrt(np.maximum(np.einsum("i,kij,j->k", psi, out["alpha_cov"], psi), 0))
        return {"t": self.t, "mean": mean, "std": std}

    def marker_series(self, m: int) -> dict:
        """Measured, prior, posterior and (when known) true deflection of marker ``m``."""
        with self._lock:
            out = self.current
        d = {"t": self.t, "measured": self.measured[:, m], "prior": out["prior_mm"][:, m],
             "posterior": out["posterior_mm"][:, m]}
        if self.truth_deflection is not None:
            d["truth"] = self.truth_deflection[:, m]
        return d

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
