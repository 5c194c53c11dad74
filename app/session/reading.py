"""Reading a session's results for the app: a frame's view, a point's or a marker's series, the
occlusion states, the panel's metrics, a picked membrane point (:class:`ReadingMixin`, a part
of :class:`app.session.Session`)."""

from __future__ import annotations

import math
import threading

import numpy as np

from estimator import FilterRun, deflection_series, modal_std, point_rows
from estimator.run.calibration import run_scale
from estimator.run.smoother import smooth

from ..evaluation.metrics import error_stats, evaluate
from ..pipeline.plan import DEFAULT_SKIP_S
from ..pipeline.run import assemble_results
from .views import COLOR_BY, COORDINATES, ESTIMATES, FrameView, MarkerSeries, PanelMetrics, PointSeries


class ReadingMixin:
    """The read-outs of :class:`app.session.Session`."""

    def _metrics(self, run: FilterRun, is_meas: np.ndarray) -> PanelMetrics:
        """``membrane evaluate``'s numbers for this run (the same function on the same results),
        with the start-up shortened on a short recording (``skip_s``, shown in the panel)."""
        results = assemble_results(run, self.frame, self.xy, self.measured)
        if self.poi is not None and self.poi.any():
            results.extra["is_point_of_interest"] = self.poi
        return self.results_metrics(results, is_meas)

    def results_metrics(self, results, is_meas: np.ndarray) -> PanelMetrics:
        """The panel's numbers of a results file over this session's input (:meth:`_metrics`;
        also a point model's, :mod:`app.session.points`): held-out one frame ahead and at the
        results' first horizon."""
        skip = min(DEFAULT_SKIP_S, 0.3 * (self.t[-1] - self.t[0]))
        truth = self.recording.truth if self.truth_deflection is not None else None
        ev = evaluate(results, truth, horizons=(float(results.horizons_s[0]),), skip_s=skip, baselines=False,
                      methods=())
        rows, held = ev.rows, ~is_meas
        d100 = error_stats(results.ahead_mm[0], ev.reference_mm, held, rows)
        # the 3-D error is evaluate's too (app.evaluation.positions: the results' 3-D positions against the truth)
        h3d = ev.positions["prior"]["held_out"] if truth is not None and ev.positions else None
        cov = ev.calibration["prior_held_out"].within_1sigma
        return PanelMetrics(reference=ev.reference, skip_s=float(skip), held_out=ev.paper_table["prior_held_out"],
                            measurement=ev.paper_table["prior_measurement"], held_out_100ms=d100,
                            available_per_frame=ev.available_per_frame, within_1sigma=cov, held_out_3d=h3d)

    def smoothed(self, *, wait: bool = True):
        """The RTS-smoothed estimate of the current model (:func:`estimator.run.smoother.smooth`),
        computed once per model: with ``wait`` False, None until it is ready (it is computed in
        the background and :attr:`listeners` hear ``(generation, None)``). A ValueError when
        the model cannot be smoothed (the setpoint method)."""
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
                            run.prior_std_mm[:, m] * self._prior_std_scale(cur))

    def _prior_std_scale(self, cur) -> np.ndarray:
        """(F,) the factor of the prior's reported standard deviation in the current model's run,
        as the results file has it (:func:`estimator.run.calibration.run_scale`); once per run."""
        with self._lock:
            hit = self._scale_cache
        if hit is not None and hit[0] is cur:
            return hit[1]
        scale = run_scale(cur.run, self.measured)
        with self._lock:
            self._scale_cache = (cur, scale)
        return scale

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

