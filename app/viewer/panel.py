"""The GUI panel: the model's widgets, Fit, A/B, Save, Export and the session's results
coming back (:class:`PanelMixin`, a part of :class:`app.viewer.MembraneApp`)."""

from __future__ import annotations

import re
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import viser.uplot as uplot

from common.units import hz_to_rad_s, rad_s_to_hz
from estimator import METHODS, ModelParams

from ..pipeline.plan import with_user_changes
from ..session import COLOR_BY, COORDINATES, ESTIMATES, Selection
from .drawing import colorbar
from .patches import gui_guard, latest_wins, reported
from .plots import BAND, plot_scales

#: Exports of a recording the app keeps in its export folder (older ones are removed).
MAX_EXPORTS = 5


def prune_exports(root: Path, name: str, *, keep: int) -> int:
    """Remove all but the ``keep`` newest export folders of recording ``name`` under ``root``
    (only folders the app made: ``NAME-YYYYmmdd-HHMMSS[-n]`` holding an ``index.html``)."""
    pattern = re.compile(re.escape(name) + r"-\d{8}-\d{6}(-\d+)?$")
    mine = sorted((p for p in root.glob(f"{name}-*") if p.is_dir() and pattern.match(p.name)
                   and (p / "index.html").is_file()), key=lambda p: p.stat().st_mtime)
    old = mine[:-keep] if keep > 0 else mine
    for p in old:
        shutil.rmtree(p, ignore_errors=True)
    return len(old)


class PanelMixin:
    """The GUI panel of :class:`app.viewer.MembraneApp` and its callbacks."""

    def _build_gui(self) -> None:
        gui, s = self.server.gui, self.s
        F = s.n_frames
        with gui.add_folder("Playback"):
            self.g_frame = gui.add_slider("Frame", min=0, max=F - 1, step=1, initial_value=0)
            self.g_play = gui.add_checkbox("Play", initial_value=False)
            self.g_speed = gui.add_slider("Speed", min=0.1, max=2.0, step=0.1, initial_value=1.0)
            with gui.add_folder("Step", expand_by_default=False):
                b1 = gui.add_button("Previous frame")
                b2 = gui.add_button("Next frame")
            self.g_time = gui.add_markdown("")
        with gui.add_folder("Occlusions", expand_by_default=False):
            self.g_occlusion_marker = gui.add_checkbox("Only the plotted marker", initial_value=False)
            self.g_previous_occlusion = gui.add_button("Previous occlusion")
            self.g_next_occlusion = gui.add_button("Next occlusion")
            self.g_occlusion_status = gui.add_markdown("")
            self.g_occlusion_stats = gui.add_markdown(self._occlusion_md())
        self.g_previous_occlusion.on_click(reported(self, lambda _: self._step_occlusion(-1)))
        self.g_next_occlusion.on_click(reported(self, lambda _: self._step_occlusion(1)))
        b1.on_click(reported(self, lambda _: self.show(self.frame - 1)))
        b2.on_click(reported(self, lambda _: self.show(self.frame + 1)))
        # value widgets run latest-wins (a flood of changes is one run at a time, the newest;
        # app.viewer.patches.GuiGuard); the model's widgets share one group, as each change
        # re-reads them all
        on = self._on_value
        on(self.g_frame, lambda _: None if self._suppress else self.show(int(self.g_frame.value)))
        on(self.g_play, lambda _: self._set_playing(bool(self.g_play.value)))
        p, sel = s.model, s.selection
        with gui.add_folder("Model"):
            self.g_M = gui.add_number("M (radial modes)", initial_value=p.M, min=1, max=12, step=1)
            self.g_N = gui.add_number("N (angular order)", initial_value=p.N, min=0, max=12, step=1)
            self.g_mu = gui.add_slider("mu", min=50.0, max=5000.0, step=10.0, initial_value=p.mu)
            self.g_damping = gui.add_slider("d", min=0.0, max=2.0, step=0.01, initial_value=p.d)
            self.g_rho = gui.add_slider("rho", min=0.01, max=0.5, step=0.01, initial_value=p.rho)
            self.g_omega_hz = gui.add_slider("omega (Hz)", min=0.2, max=3.0, step=0.001,
                                          initial_value=float(np.clip(rad_s_to_hz(p.omega), 0.2, 3.0)))
            self.g_n_tp = gui.add_number("N_TP (harmonics)", initial_value=p.n_tp, min=0, max=15, step=1)
            self.g_n_te = gui.add_number("N_TE (excitation shapes)", initial_value=p.n_te, min=1, max=10, step=1)
            self.g_sigma_w = gui.add_number("sigma_w", initial_value=p.sigma_w, min=0.0, max=1e6, step=0.1)
            self.g_sigma_v_mm = gui.add_number("sigma_v (mm)", initial_value=p.sigma_v_mm, min=0.001, max=100.0,
                                               step=0.05)
            self.g_sigma_theta = gui.add_number("sigma_theta", initial_value=p.sigma_theta, min=0.0, max=1e6, step=0.1)
            self.g_method = gui.add_dropdown("Excitation method", options=METHODS, initial_value=p.method)
            self.g_n_measurement = gui.add_number("Measurement points", initial_value=sel.n_measurement, min=1,
                                          max=s.n_markers, step=1)
            self.g_seed = gui.add_number("Selection seed", initial_value=sel.seed, min=0, max=2**31 - 1, step=1)
            self.g_progress = gui.add_progress_bar(100.0, animated=False)
            self.g_status = gui.add_markdown("model ready")
            with gui.add_folder("Fit to the data"):
                self.g_fit = gui.add_button("Fit mu, d, noise and omega",
                                            hint="maximum-likelihood fit on the cached measurements, in the background")
                # held-out markers by default: a recording's tracks have errors correlated in time, and the
                # innovation likelihood then prefers a soft membrane that follows them (README, "Which fit
                # objective")
                self.g_fit_objective = gui.add_dropdown("Objective", options=("held-out-markers", "innovations"),
                                                        initial_value="held-out-markers")
                self.g_undo = gui.add_button("Undo fit", disabled=True)
                self.g_apply_fit = gui.add_button("Apply the fit anyway", disabled=True,
                                                  hint="a fit that predicts held-out markers worse than its start is "
                                                       "not applied unless you apply it")
                self.g_fit_status = gui.add_markdown("")
                self.g_save = gui.add_button("Save model", disabled=self.save_dir is None,
                                             hint="write the current model as fitted.json (what run --params reads) "
                                                  "into the folder given by membrane app --save-dir")
                self.g_save_status = gui.add_markdown("" if self.save_dir is not None else
                                                      "saving is off: start the app with --save-dir FOLDER")
        self.g_save.on_click(reported(self, self._on_save))
        self.g_fit.on_click(reported(self, self._on_fit))
        self.g_undo.on_click(reported(self, self._on_undo))
        self.g_apply_fit.on_click(reported(self, self._on_apply_fit))
        for h in self._model_widgets():
            on(h, self._on_model_change, group="model")
        guard = gui_guard(self.server)
        if guard is not None:
            guard.on_dropped = self._on_dropped_change
        with gui.add_folder("View"):
            with gui.add_folder("Camera", expand_by_default=False):
                self.g_view_membrane = gui.add_button("Frame the membrane")
                self.g_view_left = gui.add_button("Look through the left camera")
                self.g_view_timeline = gui.add_button("Look at the timeline")
            self.g_color = gui.add_dropdown("Colour by", options=COLOR_BY, initial_value=COLOR_BY[0],
                                            hint="the membrane's deflection or sigma, or the held-out markers' error")
            cmap, lo, hi, label = self.color_scale()
            self.g_colorbar = gui.add_image(colorbar(cmap, lo, hi, label), label="scale", format="png")
            self.g_exaggerate = gui.add_slider("Exaggerate deflection x", min=1.0, max=50.0, step=1.0,
                                               initial_value=1.0, hint="scales the deflection of the membrane and "
                                                                       "of every marker alike (display only)")
            self.g_estimate = gui.add_dropdown("Estimate", options=ESTIMATES, initial_value=ESTIMATES[0],
                                               hint="filtered: from the frames so far; smoothed (RTS): from all frames")
            self.g_marker = gui.add_slider("Plotted marker", min=0, max=s.n_markers - 1, step=1,
                                           initial_value=self.selected_marker)
        self.g_view_membrane.on_click(reported(self, lambda e: self._set_view(e, "membrane")))
        self.g_view_left.on_click(reported(self, lambda e: self._set_view(e, "left")))
        self.g_view_timeline.on_click(reported(self, lambda e: self._set_view(e, "timeline")))
        on(self.g_color, lambda _: self._recolor())
        on(self.g_estimate, self._on_estimate)
        on(self.g_exaggerate, lambda _: self.show(self.frame))
        on(self.g_marker, lambda _: self._select_marker(int(self.g_marker.value)))
        with gui.add_folder("Compare (A/B)", expand_by_default=False):
            self.g_pin = gui.add_button("Pin the current model as B",
                                        hint="B's predictions stay in the scene (purple), the plot and the metrics "
                                             "while you change the model (A)")
            self.g_unpin = gui.add_button("Clear B", disabled=True)
            self.g_ab_status = gui.add_markdown("")
        self.g_pin.on_click(reported(self, lambda _: self._pin_b(True)))
        self.g_unpin.on_click(reported(self, lambda _: self._pin_b(False)))
        with gui.add_folder("Export", expand_by_default=False):
            self.g_export_every = gui.add_number("Every n-th frame", initial_value=4, min=1, max=100, step=1)
            self.g_export = gui.add_button("Export playback", hint="a viser scene recording and a static HTML page "
                                                                   "that opens offline (the 3-D scene only: no panel)")
            self.g_export_status = gui.add_markdown("")
        self.g_export.on_click(reported(self, self._on_export))
        with gui.add_folder("Images"):
            if s.has_images:
                w, h = s.calibration.image_size
                blank = np.zeros((h, w, 3), np.uint8)
                self.g_left = gui.add_image(blank, label="left", format="jpeg", jpeg_quality=85)
                self.g_right = gui.add_image(blank, label="right", format="jpeg", jpeg_quality=85)
            else:          # a tracks file: 3-D positions only
                self.g_left = self.g_right = None
                gui.add_markdown(f"No images: `{s.source.name}` is a tracks file (the markers' 3-D positions "
                                 "only). The membrane, the markers, the plots and the timeline come from them.")
        with gui.add_folder("Plots"):
            # the x axis in seconds (not clock times) and the y range from the data that exist: uPlot
            # cannot range a series that is NaN throughout (no B pinned, no respiratory series), and
            # then draws no line at all
            self.g_coordinate = gui.add_dropdown("Plotted coordinate", options=COORDINATES, initial_value="deflection",
                                                 hint="a marker's deflection along the normal, or its world (left "
                                                      "camera) x, y or z: measured and true positions move "
                                                      "sideways too, the membrane model's only along the normal")
            on(self.g_coordinate, self._on_coordinate)
            data = self._plot_data()
            self.g_deflection_plot = gui.add_uplot(data, self._plot_series(), title="deflection [mm]", aspect=1.6,
                                        scales=plot_scales(data, BAND), bands=(uplot.Band(series=BAND,
                                                                                fill="rgba(0,0,255,0.12)"),))
            data = self._err_data()
            self.g_error_plot = gui.add_uplot(data, (uplot.Series(label="t [s]"),
                                              uplot.Series(label="|prior - reference|", stroke="red", width=1)),
                                       title="error [mm]", aspect=2.2, scales=plot_scales(data))
            data = self._freq_data()
            self.g_frequency_plot = gui.add_uplot(data, self._freq_series(), title="excitation frequency [Hz]",
                                        aspect=2.2, scales=plot_scales(data, BAND), bands=(uplot.Band(series=BAND,
                                                                                            fill="rgba(128,0,128,0.15)"),))
            data = self._nis_data()
            self.g_nis_plot = gui.add_uplot(data, (
                uplot.Series(label="t [s]"), uplot.Series(label="NIS / m", stroke="black", width=1),
                uplot.Series(label="chi2 2.5 %", stroke="rgba(0,128,0,0.4)", width=1),
                uplot.Series(label="chi2 97.5 %", stroke="rgba(0,128,0,0.4)", width=1)),
                title="innovations: NIS per measurement, and its 95 % band", aspect=2.2, scales=plot_scales(data),
                bands=(uplot.Band(series=(3, 2), fill="rgba(0,128,0,0.12)"),))
            self.g_metrics = gui.add_markdown(self._metrics_md())

    def _on_value(self, handle, fn, group: str | None = None) -> None:
        """``fn`` as ``handle``'s update callback: its failures the sender's notification, run
        latest-wins in ``group`` (app.viewer.patches.latest_wins)."""
        latest_wins(self.server, handle, reported(self, fn), group)

    def _model_widgets(self) -> tuple:
        return (self.g_M, self.g_N, self.g_mu, self.g_damping, self.g_rho, self.g_omega_hz, self.g_n_tp, self.g_n_te,
                self.g_sigma_w, self.g_sigma_v_mm, self.g_sigma_theta, self.g_method, self.g_n_measurement,
                self.g_seed)

    def _on_dropped_change(self, group: str) -> None:
        """A change whose client left before its turn is not run: the widgets show again the
        model asked for last (the session's, or the re-run in progress)."""
        if group == "model":
            self._sync_widgets(*self._requested) if getattr(self, "_requested", None) else self._sync_widgets()

    def panel_model(self) -> tuple[ModelParams, Selection]:
        def as_int(h, name):
            v = h.value
            if v is None or not np.isfinite(v) or float(v) != int(v):
                raise ValueError(f"{name} must be a whole number, got {v!r}")
            return int(v)

        def as_float(h, name):
            v = h.value
            if v is None or not np.isfinite(float(v)):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
            return float(v)

        base = self.s.model.with_method(str(self.g_method.value))
        values = dict(
            M=as_int(self.g_M, "M"), N=as_int(self.g_N, "N"), mu=as_float(self.g_mu, "mu"),
            d=as_float(self.g_damping, "d"), rho=as_float(self.g_rho, "rho"),
            omega=hz_to_rad_s(as_float(self.g_omega_hz, "omega")), n_tp=as_int(self.g_n_tp, "N_TP"),
            n_te=as_int(self.g_n_te, "N_TE"), sigma_w=as_float(self.g_sigma_w, "sigma_w"),
            sigma_v_mm=as_float(self.g_sigma_v_mm, "sigma_v"), sigma_theta=as_float(self.g_sigma_theta, "sigma_theta"))
        # the controls the user moved (a float control's round trip is not a move): the plan's rule
        # stops the search of what was set by hand (app.pipeline.plan.with_user_changes)
        moved = {k: v for k, v in values.items() if not _same(v, getattr(base, k))}
        model = with_user_changes(base.replace(**values), moved)
        return model, Selection(as_int(self.g_n_measurement, "measurement points"), as_int(self.g_seed, "seed"))

    def _on_fit(self, event) -> None:
        self._fitting = True           # before the fit starts: its results may arrive at once
        try:
            self.s.fit(objective=str(self.g_fit_objective.value))
        except ValueError as e:
            self._fitting = False
            self.g_fit_status.content = f"**cannot fit:** {e}"
            return
        self.g_status.content = "fitting ..."
        threading.Thread(target=self._watch_progress, daemon=True).start()

    def _on_save(self, event) -> None:
        """The current model into ``save_dir/fitted.json``, atomically (a client cannot choose the path)."""
        if self.save_dir is None:
            self.g_save_status.content = "saving is off: start the app with --save-dir FOLDER"
            return
        out = self.s.save_model(Path(self.save_dir) / "fitted.json")
        self.g_save_status.content = f"wrote `{out}` (membrane run ... --params {out.name} reads it)"

    def _on_apply_fit(self, event) -> None:
        self._fitting = True
        if not self.s.apply_pending_fit():
            self._fitting = False
        self.g_apply_fit.disabled = True
        self.g_undo.disabled = self.s.previous_model is None

    def _on_undo(self, event) -> None:
        self._fitting = True            # the widgets follow the restored model when it is installed (set
        if self.s.undo_fit() is None:   # before: the re-run of a short recording may finish at once)
            self._fitting = False
        else:
            self.g_undo.disabled = True
            self.g_fit_status.content = "previous values restored"
            threading.Thread(target=self._watch_progress, daemon=True).start()

    def _on_export(self, event) -> None:
        """Export the playback in the background (app.export); the page is then downloaded by the
        client that asked, and the files stay in :attr:`export_root` (``membrane-exports/`` of the
        folder the app was started in)."""
        if self.exporter is None:
            raise ValueError("this app has no export (it is itself an export, or was made without one)")
        every = int(self.g_export_every.value)
        client = getattr(event, "client", None)
        lock = self.__dict__.setdefault("_export_lock", threading.Lock())
        if not lock.acquire(blocking=False):             # one export at a time per server
            raise ValueError("an export is already running on this server; wait for it to finish")
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = Path(self.export_root) / f"{self.s.name}-{stamp}"
        n = 1
        while out.exists():
            n += 1
            out = Path(self.export_root) / f"{self.s.name}-{stamp}-{n}"
        self.g_export_status.content = f"exporting every {every}th frame to `{out}` ..."

        def work():
            try:
                res = self.exporter(self.s, out, every=every, color_by=self._color_by,
                                      exaggerate=float(self.g_exaggerate.value))
            except Exception as e:  # noqa: BLE001 - reported in the panel, the app keeps serving
                self.g_export_status.content = f"**export failed:** {type(e).__name__}: {e}"
                return
            finally:
                lock.release()
            removed = prune_exports(Path(self.export_root), self.s.name, keep=MAX_EXPORTS)
            if removed:
                self.s.log(f"removed {removed} older export(s) from {self.export_root} (the newest {MAX_EXPORTS} are "
                           "kept)")
            self.last_export = res
            self.g_export_status.content = (f"exported {res['frames']} frames ({res['bytes'] / 1e6:.1f} MB) to "
                                            f"`{res['paths']['html']}` (opens offline) and `{res['paths']['viser']}`")
            if client is not None:
                try:
                    client.send_file_download("membrane-playback.html", res["paths"]["html"].read_bytes())
                except Exception:  # noqa: BLE001 - the client left meanwhile: the files remain
                    pass

        threading.Thread(target=work, daemon=True, name="membrane-export").start()

    def _pin_b(self, on: bool, b=None) -> None:
        """A/B: pin the current model as B (its run and metrics are kept as they are), or ``b`` (a
        point model's :class:`app.session.points.PointComparison`), or clear it."""
        self.b_model = (b if b is not None else self.s.current) if on else None
        self.g_unpin.disabled = not on
        if on and hasattr(self.b_model, "describe"):
            self.g_ab_status.content = self.b_model.describe()
        elif on:
            p = self.b_model.model
            self.g_ab_status.content = (f"B: M={p.M}, N={p.N}, mu={p.mu:g}, d={p.d:g}, sigma_v={p.sigma_v_mm:g} mm; "
                                        "change the model to compare it (A) with B")
        else:
            self.g_ab_status.content = ""
        self.g_metrics.content = self._metrics_md()
        self._refresh_plots()
        self.show(self.frame)

    def _on_estimate(self, event) -> None:
        self._estimate = str(self.g_estimate.value)
        if self._estimate == "smoothed":
            try:
                if self.s.smoothed(wait=False) is None:
                    self.g_status.content = "smoothing over all frames ..."
                    return                      # drawn when it is ready (the session's listeners)
            except ValueError as e:
                self._estimate = "filtered"
                targets = [event.client] if getattr(event, "client", None) is not None else \
                    self.server.get_clients().values()
                for c in targets:
                    c.add_notification("Cannot smooth", str(e), color="yellow", auto_close_seconds=8.0)
        self._refresh_plots()
        self.show(self.frame)

    def _sync_widgets(self, model: ModelParams | None = None, selection: Selection | None = None) -> None:
        """The model's widgets show the session's model (after a fit or an undo) or ``model``
        and ``selection``, without triggering a re-run."""
        p = self.s.model if model is None else model
        sel = self.s.selection if selection is None else selection
        self._syncing = True
        try:
            for h, v in ((self.g_M, p.M), (self.g_N, p.N), (self.g_n_tp, p.n_tp), (self.g_n_te, p.n_te),
                         (self.g_sigma_w, p.sigma_w), (self.g_sigma_v_mm, p.sigma_v_mm),
                         (self.g_sigma_theta, p.sigma_theta),
                         (self.g_method, p.method), (self.g_n_measurement, sel.n_measurement), (self.g_seed, sel.seed)):
                h.value = v
            for h, v in ((self.g_mu, p.mu), (self.g_damping, p.d), (self.g_rho, p.rho),
                         (self.g_omega_hz, rad_s_to_hz(p.omega))):
                h.value = float(np.clip(v, h.min, h.max))    # a slider shows its end when the value is beyond it
        finally:
            self._syncing = False

    def _on_model_change(self, event) -> None:
        if self._syncing:
            return
        targets = [event.client] if getattr(event, "client", None) is not None else self.server.get_clients().values()
        if getattr(self, "_fitting", False):
            # a change now would stop the fit and be overwritten by what it installs: refused, said
            self._sync_widgets(*self._requested) if getattr(self, "_requested", None) else self._sync_widgets()
            for c in targets:
                c.add_notification("Fit running", "the model cannot be changed while Fit runs (or its result is "
                                   "installed); the panel shows the model again. Change it when the fit has ended.",
                                   color="yellow", auto_close_seconds=8.0)
            return
        try:
            model, selection = self.panel_model()
            self.s.set_model(model, selection)
        except Exception as e:  # noqa: BLE001 - any refusal is the sender's notification, not a traceback
            self.g_status.content = f"**invalid, last valid model kept:** {e}"
            for c in targets:
                c.add_notification("Invalid model", str(e), color="red", auto_close_seconds=8.0)
            return
        self._requested = (model, selection)
        self.g_status.content = "re-running the estimator ..."
        threading.Thread(target=self._watch_progress, daemon=True).start()

    def _watch_progress(self) -> None:
        while self.s.busy:
            self.g_progress.value = 100.0 * self.s.progress
            if getattr(self, "_fitting", False):
                self.g_fit_status.content = self.s.fit_status
            time.sleep(0.05)

    def _on_results(self, generation: int, error: str | None = None) -> None:
        self.g_progress.value = 100.0
        self._requested = None            # the session's model is the one asked for last (or the last valid)
        if error is not None:
            if getattr(self, "_fitting", False):
                self._fitting = False
                self.g_fit_status.content = self.s.fit_status
            self.g_status.content = f"**the re-run failed, last valid model kept:** {error}"
            for c in self.server.get_clients().values():
                c.add_notification("Model failed", error, color="red", auto_close_seconds=10.0)
            return
        if getattr(self, "_fitting", False):
            self._fitting = False
            self._sync_widgets()
            pending = self.s.pending_fit is not None
            self.g_fit_status.content = (self.s.fit_status if (self.s.previous_model is not None or pending)
                                         else "previous values restored")
            self.g_undo.disabled = self.s.previous_model is None
            self.g_apply_fit.disabled = not pending
        p, sel = self.s.model, self.s.selection
        switched = [(tk, mu) for tk, _, mu, sw in getattr(self.s.current.run, "mu_identified", ()) if sw]
        self.g_status.content = (f"model ready (run {generation}): M={p.M}, N={p.N}, method {p.method}, "
                                 f"{sel.n_measurement} measurement points"
                                 + "".join(f"; mu identified at {tk:.1f} s: {mu:.4g}, the model from there on"
                                           for tk, mu in switched))
        self.g_metrics.content = self._metrics_md()
        self.timeline.image = self._timeline_image()          # gate rejections and held-out markers change
        self._update_colorbar()
        self.g_occlusion_stats.content = self._occlusion_md()
        self._refresh_plots()
        self.show(self.frame)


def _same(a, b) -> bool:
    """Whether a control's value is the model's (floats to a relative 1e-9)."""
    if isinstance(a, float) or isinstance(b, float):
        return abs(float(a) - float(b)) <= 1e-9 * max(abs(float(a)), abs(float(b)), 1e-300)
    return a == b
