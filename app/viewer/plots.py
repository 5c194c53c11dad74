"""The panel's plots (deflection, frequency, error, NIS) and metrics: their series from the
session, ranged on the lines drawn (:class:`PlotsMixin`, a part of :class:`app.viewer.MembraneApp`)."""

from __future__ import annotations

import numpy as np
import viser.uplot as uplot

from ..session import COORDINATES

BAND = (2, 3)                                 # the deflection and frequency plots' +-2 sigma band series


def y_range(data, bands=()) -> tuple[float, float]:
    """The y range of a plot's series (data[1:]) from their finite values, padded by 5 %: each
    series' 0.5-99.5 % range, so that the filter's start does not flatten the rest of the plot.
    The series at indices ``bands`` (a +-2 sigma envelope) are left out when others have data: an
    acquisition's or a restart's prior band of tens of mm for a second would otherwise squash a
    real heart's few millimetres into a line (seen on the heart phantom)."""
    ys = [np.asarray(d, dtype=np.float64) for i, d in enumerate(data) if i and i not in bands]
    finite = [f for f in (y[np.isfinite(y)] for y in ys) if f.size]
    if not finite and bands:
        return y_range(data)
    if not finite:
        return -1.0, 1.0
    lo = min(float(np.percentile(f, 0.5)) for f in finite)
    hi = max(float(np.percentile(f, 99.5)) for f in finite)
    pad = 0.05 * (hi - lo) if hi > lo else max(abs(hi), 1.0) * 0.05
    return lo - pad, hi + pad


def x_range(data) -> tuple[float, float]:
    """The x range of a plot: its time axis' first and last finite value (s), widened to 1 s
    around a single time."""
    t = np.asarray(data[0], dtype=np.float64)
    t = t[np.isfinite(t)]
    if not t.size:
        return 0.0, 1.0
    lo, hi = float(t.min()), float(t.max())
    return (lo, hi) if hi > lo else (lo - 0.5, lo + 0.5)


def plot_scales(data, bands=()) -> dict:
    """x in seconds over the recording's span, y fixed to the range of the data that exist (see
    :func:`y_range`). Both are given as fixed ranges: a chart that viser's client re-creates when
    the scales change could otherwise come up with an x scale of null bounds and draw nothing at
    all (seen in Chromium, once in about 10 model changes, until the next redraw set the scale)."""
    return {"x": uplot.Scale(time=False, range=x_range(data)),
            "y": uplot.Scale(auto=False, range=y_range(data, bands))}


def set_plot(handle, data, bands=()) -> None:
    """New data for a plot, and its ranges when they moved (a new message only then)."""
    new = plot_scales(data, bands)
    old = handle.scales or {}
    if any(key not in old or old[key].get("range") is None
           or not np.allclose(old[key]["range"], new[key]["range"], rtol=1e-6, atol=1e-9) for key in ("x", "y")):
        handle.scales = new
    handle.data = data


class PlotsMixin:
    """The plots' series and the metrics of :class:`app.viewer.MembraneApp`."""

    def _plot_series(self):
        return (uplot.Series(label="t [s]"),
                uplot.Series(label="measured", stroke="gray", width=0, points=uplot.Series_Points(show=True, size=3)),
                uplot.Series(label="prior + 2 sigma", stroke="rgba(0,0,255,0.3)", width=1),
                uplot.Series(label="prior - 2 sigma", stroke="rgba(0,0,255,0.3)", width=1),
                uplot.Series(label="now", stroke="red", width=0, points=uplot.Series_Points(show=True, size=9)),
                uplot.Series(label="prior", stroke="blue", width=1),
                uplot.Series(label="posterior", stroke="green", width=1),
                uplot.Series(label="truth", stroke="black", width=1),
                uplot.Series(label="smoothed", stroke="orange", width=1),
                uplot.Series(label="B prior", stroke="rgb(150,40,200)", width=1, dash=[4, 3]),
                uplot.Series(label="not locked", stroke="rgb(235,195,30)", width=6))

    def _plot_data(self):
        s = self.s
        nan = np.full(s.n_frames, np.nan)
        now = nan.copy()
        k = int(np.clip(self.frame, 0, s.n_frames - 1))
        if self.selected_point is not None:
            ps = s.point_series(self.selected_point)
            now[k] = ps.mean[k]
            band = (nan, nan) if ps.std is None else (ps.mean + 2 * ps.std, ps.mean - 2 * ps.std)
            data = (ps.t, nan, *band, now, nan, ps.mean, nan, nan, nan)
        else:
            d = s.marker_coordinate_series(self.selected_marker, self._coordinate)
            now[k] = d.prior[k]
            b = nan if self.b_model is None else self._b_series(self.selected_marker)
            data = (d.t, d.measured, d.prior + 2 * d.prior_std, d.prior - 2 * d.prior_std, now, d.prior, d.posterior,
                    nan if d.truth is None else d.truth, nan if d.smoothed is None else d.smoothed, b)
        return (*data, self._unlocked_band(data))

    def _b_positions(self) -> np.ndarray | None:
        """B's predicted 3-D positions (F, n_markers, 3) when B predicts them (a point model,
        :class:`app.session.points.PointPrediction`); None for a membrane model, whose positions
        are its rest points moved along the normal by its deflections."""
        return getattr(self.b_model.run, "position_prior_mm", None)

    def _b_series(self, m: int) -> np.ndarray:
        """B's prediction of marker ``m`` in the plotted coordinate: a point model's predicted 3-D
        position's world coordinate, or a deflection (and a membrane model's rest point moved by it)."""
        pos = self._b_positions()
        if self._coordinate != "deflection" and pos is not None:
            return pos[:, m, "xyz".index(self._coordinate)]
        return self.s.model_coordinate(m, self.b_model.run.prior_mm[:, m], self._coordinate)

    def _on_coordinate(self, event) -> None:
        value = str(self.g_coordinate.value)
        if value not in COORDINATES:
            raise ValueError(f"coordinate must be one of {COORDINATES}, got {value!r}")
        self._coordinate = value
        self.g_deflection_plot.title = ("deflection [mm]" if value == "deflection" else
                             f"{value} [mm] (world; selected marker)")
        self._refresh_plots()

    def _unlocked_band(self, data) -> np.ndarray:
        """The frames where the estimator is not locked (:func:`estimator.run.horizon.locked_frames`: its
        predictions ahead there are the fallback), as a thick yellow line along the bottom of the plot;
        NaN (no line) where it is locked."""
        locked = self.s.current.run.locked
        n = np.asarray(data[0]).size
        if locked is None or locked.shape != (n,):
            return np.full(n, np.nan)
        lo, _ = y_range(data, BAND)
        return np.where(locked, np.nan, lo)

    def _freq_series(self):
        return (uplot.Series(label="t [s]"), uplot.Series(label="cardiac", stroke="purple", width=1),
                uplot.Series(label="+ 2 sigma", stroke="rgba(128,0,128,0.3)", width=1),
                uplot.Series(label="- 2 sigma", stroke="rgba(128,0,128,0.3)", width=1),
                uplot.Series(label="respiratory", stroke="teal", width=1))

    def _freq_data(self):
        run = self.s.current.run
        f, sd = run.omega_hz, run.omega_std_hz
        resp = f[:, 1] if f.shape[1] > 1 else np.full(f.shape[0], np.nan)
        return (run.t, f[:, 0], f[:, 0] + 2 * sd[:, 0], f[:, 0] - 2 * sd[:, 0], resp)

    def _nis_data(self):
        """NIS per measurement of each update, with the 95 % interval a consistent filter's would
        lie in (chi2 with m degrees of freedom, over m), frame by frame."""
        from scipy.special import chdtri  # chi2's quantiles (scipy.stats takes a second to import)

        run = self.s.current.run
        m = run.used.sum(axis=1).astype(float)
        ok = (m > 0) & np.isfinite(run.nis)
        ratio = np.where(ok, run.nis / np.maximum(m, 1), np.nan)
        lo = np.where(ok, chdtri(np.maximum(m, 1), 0.975) / np.maximum(m, 1), np.nan)
        hi = np.where(ok, chdtri(np.maximum(m, 1), 0.025) / np.maximum(m, 1), np.nan)
        return (run.t, ratio, lo, hi)

    def _err_data(self):
        s = self.s
        d = s.marker_series(self.selected_marker)
        ref = d.measured if d.truth is None else d.truth
        return (d.t, np.abs(d.prior - ref))

    def _refresh_plots(self) -> None:
        set_plot(self.g_deflection_plot, self._plot_data(), BAND)
        set_plot(self.g_error_plot, self._err_data())
        set_plot(self.g_frequency_plot, self._freq_data(), BAND)
        if hasattr(self, "g_nis_plot"):
            set_plot(self.g_nis_plot, self._nis_data())
        self._plot_frame = self.frame

    def _metrics_md(self) -> str:
        m = self.s.current.metrics
        f = lambda x: "n/a" if x is None else f"{x:.3f}"  # noqa: E731
        pct = lambda x: "n/a" if x is None else f"{100 * x:.0f} %"  # noqa: E731
        text = (f"**Metrics**: `membrane evaluate --skip {m.skip_s:.1f}`'s, against the {m.reference} "
                f"(deflections along the membrane's normal, in the vision's frame)\n\n"
                f"- held-out, one frame ahead: mean {f(m.held_out.mean)} mm, max {f(m.held_out.max)} mm\n"
                f"- held-out, 100 ms ahead: mean {f(m.held_out_100ms.mean)} mm\n"
                f"- measurement points: mean {f(m.measurement.mean)} mm, max {f(m.measurement.max)} mm\n"
                f"- held-out errors within one predicted sigma: {pct(m.within_1sigma)} (68 % is honest)\n"
                f"- measurements used per frame: {m.available_per_frame:.1f}")
        if m.held_out_3d is not None:
            text += (f"\n- held-out, one frame ahead, as 3-D distance to the true position (frame and in-plane "
                     f"errors included): mean {f(m.held_out_3d.mean)} mm, max {f(m.held_out_3d.max)} mm")
        if getattr(self, "b_model", None) is not None:
            b = self.b_model.metrics
            text += (f"\n\n**B (pinned)**: held-out one frame ahead mean {f(b.held_out.mean)} mm, max "
                     f"{f(b.held_out.max)} mm; 100 ms ahead {f(b.held_out_100ms.mean)} mm; within one sigma "
                     f"{pct(b.within_1sigma)}")
        return text
