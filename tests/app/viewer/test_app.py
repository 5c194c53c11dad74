"""The app in a real browser: Debian's Chromium driven by Playwright (installed by .ci/run).

The page loads, the scene and the GUI appear, changing a model parameter re-runs the
estimator and changes what is shown (in a second tab too), typing a frame number scrubs,
clicking the membrane selects the point that is plotted, the Fit button fits and Undo fit
restores, an
invalid value shows a notification (and the last valid model stays). A screenshot is saved
to artifacts/.
"""

import os
import time
from pathlib import Path

import numpy as np
import pytest

from benchmarks.browser_probes import CHROMIUM
from benchmarks.browser_probes import PLOT_PIXELS_JS as _PLOT_PIXELS_JS
from benchmarks.browser_probes import X_SCALES_JS as _X_SCALES_JS
from benchmarks.browser_probes import free_port as _free_port

pytestmark = pytest.mark.slow       # a browser and servers: minutes

ARTIFACTS = Path(__file__).resolve().parents[3] / "artifacts"


def _wait(cond, timeout=30.0, what="condition"):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if cond():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what() if callable(what) else what}")


def _plots_draw_their_lines(page, what: str) -> None:
    """Each plot's canvas holds pixels of a line that must be there: the prior (blue) in the
    deflection plot, the error (red), the cardiac frequency (purple), the NIS (black)."""
    need = {"deflection [mm]": "blue", "error [mm]": "red", "excitation frequency [Hz]": "purple",
            "innovations": "black"}

    def missing():
        got = dict(page.evaluate(_PLOT_PIXELS_JS))
        out = []
        for title, colour in need.items():
            counts = next((v for k, v in got.items() if k.startswith(title)), None)
            if counts is None or counts[colour] < 50:
                out.append(f"{title}: {counts}")
        return out

    _wait(lambda: not missing(), timeout=30,
          what=lambda: f"the plots' lines ({what}): {missing()}; x scales {page.evaluate(_X_SCALES_JS)}")


def _open_app(p, port: int):
    """Chromium (software WebGL) on the app at ``port``, once its model is ready: ``(browser, page)``."""
    browser = p.chromium.launch(executable_path=CHROMIUM, args=[
        "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-first-run"])
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    page.goto(f"http://127.0.0.1:{port}")
    page.wait_for_selector("canvas", timeout=60000)
    page.get_by_text("model ready", exact=False).first.wait_for(timeout=30000)
    return browser, page


@pytest.fixture(scope="module")
def app_server(short_recording, tmp_path_factory):
    from app.viewer import serve

    port = _free_port()
    server, app = serve(short_recording, port=port, block=False, log=lambda *a: None,
                        export_root=tmp_path_factory.mktemp("exports"))
    yield f"http://127.0.0.1:{port}", app
    server.stop()


def test_app_in_chromium(app_server):
    if not os.path.exists(CHROMIUM):
        pytest.fail(f"{CHROMIUM} is missing: apt-get install chromium (.ci/run does)")
    from playwright.sync_api import sync_playwright

    url, app = app_server
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=[
            "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-background-networking",
            "--disable-component-update", "--no-first-run"])
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.goto(url)
        page.wait_for_selector("canvas", timeout=60000)
        other = browser.new_page(viewport={"width": 1000, "height": 800})  # a second tab, same state
        other.goto(url)
        other.wait_for_selector("canvas", timeout=60000)
        for label in ("Playback", "Model", "M (radial modes)", "Excitation method", "Plots"):
            page.get_by_text(label, exact=True).first.wait_for(timeout=30000)
        page.get_by_text("model ready", exact=False).first.wait_for(timeout=30000)
        _plots_draw_their_lines(page, "on opening")
        page.get_by_text("Play", exact=True).first.click()             # playing: the plots still draw
        _wait(lambda: app.playing, what="playback started from the page")
        _plots_draw_their_lines(page, "playing")
        page.get_by_text("Play", exact=True).first.click()
        _wait(lambda: not app.playing, what="playback stopped")
        # 1.5 s is less than two periods: never locked, and the deflection plot says so along its bottom
        assert not app.s.current.run.locked.any()
        _wait(lambda: dict(page.evaluate(_PLOT_PIXELS_JS)).get("deflection [mm]", {}).get("yellow", 0) > 50,
              what=lambda: f"the not-locked band: {dict(page.evaluate(_PLOT_PIXELS_JS))}")
        # a model change re-runs the estimator and the page shows the new model
        before = app.s.current.metrics.held_out.mean
        assert app.s.model.N == 1                      # the default (the paper's is 3)
        box = page.get_by_label("M (radial modes)")
        box.fill("2")
        box.press("Enter")
        _wait(lambda: app.s.model.M == 2 and not app.s.busy, what="the re-run with M = 2")
        page.get_by_text("M=2, N=1", exact=False).first.wait_for(timeout=30000)
        other.get_by_text("M=2, N=1", exact=False).first.wait_for(timeout=30000)  # the other tab sees it too
        _plots_draw_their_lines(page, "after a model change")
        _plots_draw_their_lines(other, "in the other tab")
        span = (float(app.s.current.run.t[0]), float(app.s.current.run.t[-1]))   # every plot spans the recording
        for title, lo, hi in page.evaluate(_X_SCALES_JS):
            assert (lo, hi) == pytest.approx(span), f"{title}: x from {lo} to {hi}, the recording spans {span}"
        # the plotted coordinate: the selected marker's world z (measured positions, the model's
        # predicted positions), drawn, then back to the deflection
        app.g_coordinate.value = "z"
        m = app.selected_marker
        _wait(lambda: np.allclose(app.g_deflection_plot.data[1], app.s.positions[:, m, 2], equal_nan=True),
              what="the plot in z")
        page.get_by_text("z [mm] (world", exact=False).first.wait_for(timeout=30000)

        def z_prior_drawn():
            return any(title.startswith("z [mm]") and n["blue"] >= 50 for title, n in page.evaluate(_PLOT_PIXELS_JS))

        _wait(z_prior_drawn, what=lambda: f"the prior's line in z: {page.evaluate(_PLOT_PIXELS_JS)}")
        app.g_coordinate.value = "deflection"
        _wait(lambda: np.allclose(app.g_deflection_plot.data[1], app.s.measured[:, m], equal_nan=True),
              what="the plot back in deflection")
        assert app.s.current.config.n_ef == 6                  # M = 2, N = 1
        assert app.s.current.metrics.held_out.mean != before
        # scrubbing: type a frame number
        frame_box = page.locator("input[type=text]").first
        frame_box.fill("50")
        frame_box.press("Enter")
        _wait(lambda: app.frame == 50, what="frame 50")
        page.get_by_text("of 107, t = 0.694 s", exact=False).first.wait_for(timeout=30000)
        # 1.5 s is less than two periods: the panel says the estimator is not locked there
        assert not app.s.current.run.locked[50]
        page.get_by_text("not locked", exact=False).first.wait_for(timeout=30000)
        # clicking the membrane selects a point whose deflection is then plotted: through the left
        # camera (looking at the rim's centre), the canvas centre is the membrane's centre
        page.get_by_text("Camera", exact=True).first.click()
        centre = app.s.frame.center_mm * 1e-3

        def looking():
            return any(np.allclose(c.camera.look_at, centre, atol=1e-4) for c in app.server.get_clients().values())

        # a client that reports its own camera just after the server moved it can undo the move:
        # click again (up to three times), the assertion below still needs the camera moved
        for _ in range(3):
            page.get_by_text("Look through the left camera", exact=True).first.click()
            try:
                _wait(looking, timeout=10, what="")
                break
            except AssertionError:
                pass
        _wait(looking, timeout=5,
              what=lambda: "the camera looking through the left camera: looks at "
              f"{[np.round(c.camera.look_at, 5).tolist() for c in app.server.get_clients().values()]}, the rim centre "
              f"is {np.round(centre, 5).tolist()}")
        page.wait_for_timeout(1000)
        box = page.locator("canvas").first.bounding_box()
        cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        page.mouse.move(cx, cy)
        page.wait_for_timeout(500)
        page.mouse.click(cx, cy)
        _wait(lambda: app.selected_point is not None, what="a membrane point selected by a click")
        xy = app.selected_point
        assert np.hypot(*xy) < 5.0                     # the membrane's centre, within its deflection's parallax
        # the click handler sets the point, then sends its series to the plot: wait for the plot
        _wait(lambda: app.selected_point is not None and np.allclose(
            app.g_deflection_plot.data[6], app.s.point_series(app.selected_point).mean, rtol=1e-7, atol=0),
            what="the selected point's deflection in the plot")
        np.testing.assert_allclose(app.g_deflection_plot.data[6], app.s.point_series(app.selected_point).mean)
        # the plots' x axis is in seconds (not clock times), with a 2-sigma band and the frequency plot
        for plot in (app.g_deflection_plot, app.g_error_plot, app.g_frequency_plot):
            assert plot.scales["x"]["time"] is False
        assert app.g_deflection_plot.bands and np.isfinite(app.g_frequency_plot.data[1]).all()
        # the exaggeration control scales the membrane's deflection (the mesh's extent along the normal)
        def extent():
            fr = app.s.frame
            v = app.mesh_vertices / 1e-3                                          # viser units: m
            return float(np.ptp((v - fr.center_mm) @ fr.normal))
        before_ext = extent()
        box = page.locator("xpath=//label[text()='Exaggerate deflection x']"
                           "/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input[@type='text']")
        box.fill("10")
        box.press("Enter")
        _wait(lambda: float(app.g_exaggerate.value) == 10.0, what="the exaggeration set from the page")
        _wait(lambda: abs(extent() / before_ext - 10.0) < 0.5, what="the mesh ten times as deep")
        box.fill("1")
        box.press("Enter")
        _wait(lambda: abs(extent() / before_ext - 1.0) < 0.05, what="the mesh back")
        ARTIFACTS.mkdir(exist_ok=True)
        # the occlusion timeline: looked at squarely, a click at its centre jumps to the middle frame and
        # marker; a click above the centre selects a marker nearer the top (marker 0 is the top row)
        page.get_by_text("Look at the timeline", exact=True).first.click()
        centre = app.s.frame.to_world(app._tl_center) * 1e-3
        _wait(lambda: any(np.allclose(c.camera.look_at, centre, atol=1e-4) for c in app.server.get_clients().values()),
              what="the camera looking at the timeline")
        page.wait_for_timeout(1000)
        box = page.locator("canvas").first.bounding_box()
        cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        F, M = app.s.n_frames, app.s.n_markers
        page.mouse.move(cx, cy)                              # hover first: viser picks on pointer moves
        page.wait_for_timeout(500)
        page.mouse.click(cx, cy)
        page.screenshot(path=str(ARTIFACTS / "app-timeline.png"))
        _wait(lambda: abs(app.frame - F // 2) <= 2 and abs(app.selected_marker - M // 2) <= 1,
              what=lambda: f"the timeline click at its centre: frame {F // 2}, marker {M // 2} (got frame "
                           f"{app.frame}, marker {app.selected_marker})")
        page.mouse.move(cx, cy - 0.06 * box["height"])
        page.wait_for_timeout(500)
        page.mouse.click(cx, cy - 0.06 * box["height"])   # the timeline spans about +-12 % of the view's height
        _wait(lambda: app.selected_marker < M // 2 - 2 and abs(app.frame - F // 2) <= 2,
              what=lambda: f"a marker nearer the top of the timeline (selected {app.selected_marker})")
        page.screenshot(path=str(ARTIFACTS / "app-timeline.png"))
        # next occlusion: the frame the session says a marker stops being measured next
        start = app.frame
        expected = app.s.next_occlusion(start, 1)
        page.get_by_text("Occlusions", exact=True).first.click()
        page.get_by_text("Next occlusion", exact=True).first.click()
        if expected is None:
            page.get_by_text("no further occlusion", exact=False).first.wait_for(timeout=30000)
        else:
            _wait(lambda: app.frame == expected, what=f"the next occlusion at frame {expected}")
        page.get_by_text("Frame the membrane", exact=True).first.click()
        page.wait_for_timeout(1000)
        page.screenshot(path=str(ARTIFACTS / "app-framed.png"))
        # colour by the held-out markers' error: the colour bar says what and in which unit
        app.g_color.value = "error"            # (set from the server: viser's dropdown is no <select>)
        _wait(lambda: app._color_by == "error", what="colouring by the error")
        assert app.color_scale()[3] == "held-out markers: |prediction - truth| [mm]"
        page.wait_for_timeout(800)
        page.screenshot(path=str(ARTIFACTS / "app-error-colours.png"))
        app.g_color.value = "deflection"
        # export: the button writes the playback; a second page opens the static HTML from disk
        page.get_by_text("Export", exact=True).first.click()
        page.get_by_text("Export playback", exact=True).first.click()
        _wait(lambda: app.last_export is not None, timeout=120, what="the export written")
        html = app.last_export["paths"]["html"]
        assert app.last_export["frames"] == len(range(0, app.s.n_frames, 4)) and html.stat().st_size > 800_000
        viewer = browser.new_page(viewport={"width": 1000, "height": 700})
        logs = []
        viewer.on("console", lambda m: logs.append(m.text))
        viewer.goto(html.resolve().as_uri())
        viewer.wait_for_selector("canvas", timeout=60000)
        _wait(lambda: any("Embedded data loaded" in m for m in logs), what="the exported scene loaded offline")
        viewer.wait_for_timeout(1500)
        viewer.screenshot(path=str(ARTIFACTS / "app-export-offline.png"))
        viewer.close()
        # the Fit button: a background fit, the sliders follow; Undo fit puts the previous values back
        before_fit = app.s.model
        page.get_by_text("Fit mu, d, noise and omega", exact=True).first.click()
        page.get_by_text("fitted in", exact=False).first.wait_for(timeout=120000)
        _wait(lambda: not app.s.busy and app.s.last_fit is not None, timeout=120, what="the fit installed")
        fitted = app.s.last_fit.values
        assert app.s.model.sigma_v_mm == fitted["sigma_v_mm"] and app.s.model != before_fit
        err_before, err_after = app.s.fit_comparison     # the default objective (held-out markers) helped
        assert err_after <= err_before and app.s.current.metrics.held_out.mean == err_after
        page.get_by_text("before,", exact=False).first.wait_for(timeout=30000)   # both shown in the panel
        assert float(app.g_sigma_v_mm.value) == fitted["sigma_v_mm"]
        page.get_by_text("Undo fit", exact=True).first.click()
        _wait(lambda: app.s.model == before_fit and not app.s.busy, timeout=120, what="the previous model back")
        _wait(lambda: float(app.g_sigma_v_mm.value) == before_fit.sigma_v_mm, timeout=60, what="the widgets back")
        # A/B: pin the current model (N = 1) as B, change A to N = 2: both are shown, with B's metrics
        page.get_by_text("Compare (A/B)", exact=True).first.click()
        page.get_by_text("Pin the current model as B", exact=True).first.click()
        _wait(lambda: app.b_model is not None, what="B pinned")
        b_run = app.b_model.run
        box = page.get_by_label("N (angular order)")
        box.fill("2")
        box.press("Enter")
        _wait(lambda: app.s.model.N == 2 and not app.s.busy and app.s.current is not app.b_model,
              what="A re-run with N = 2")
        page.get_by_text("B (pinned)", exact=False).first.wait_for(timeout=30000)
        _wait(lambda: np.allclose(app.g_deflection_plot.data[9], b_run.prior_mm[:, app.selected_marker],
                                  equal_nan=True),
              what="B's prediction in the plot")
        assert app.b_model.model.N == 1 and app.pc["b_predicted"].points.shape[0] == app.s.n_markers
        assert not np.allclose(app.s.current.run.prior_mm, b_run.prior_mm)
        _plots_draw_their_lines(page, "with B pinned")
        page.screenshot(path=str(ARTIFACTS / "app-ab.png"))
        # an invalid combination: more modes than the collocation points allow
        box = page.get_by_label("N (angular order)")
        box.fill("9")
        box.press("Enter")
        page.get_by_text("Invalid model", exact=True).first.wait_for(timeout=30000)
        page.get_by_text("needs at least", exact=False).first.wait_for(timeout=30000)
        assert app.s.model.N == 2  # the last valid model is kept
        ARTIFACTS.mkdir(exist_ok=True)
        page.wait_for_timeout(1500)
        page.screenshot(path=str(ARTIFACTS / "app.png"))
        browser.close()
    assert (ARTIFACTS / "app.png").stat().st_size > 10000


def _ws_client_works(url: str, seconds: float = 1.0) -> bool:
    """A new websocket client connects and receives the state (it is refused, code 1011, once the
    shared state cannot be serialised)."""
    import viser
    from websockets.sync.client import connect

    with connect(url, subprotocols=[f"viser-v{viser.__version__}"], open_timeout=10, max_size=None) as ws:
        got = 0
        t0 = time.time()
        while time.time() - t0 < seconds:
            try:
                ws.recv(timeout=0.3)
                got += 1
            except TimeoutError:
                pass
        return got > 0


def test_a_mu_set_by_hand_is_not_identified(app_server):
    """The model the panel reads keeps the identification of mu while the slider shows the
    session's mu, and turns it off once the slider is moved (as a frequency set by hand is not
    searched for): a mu the user chose is the one the run uses."""
    _, app = app_server
    _wait(lambda: not app.s.busy, what="the app to be idle")
    model, _ = app.panel_model()
    assert model.identify_mu == app.s.model.identify_mu and model.mu == app.s.model.mu
    mu0 = app.g_mu.value
    try:
        app.g_mu.value = float(mu0) * 1.6
        model, _ = app.panel_model()
        assert model.identify_mu is False and model.mu == pytest.approx(float(mu0) * 1.6)
    finally:
        app.g_mu.value = mu0
        _wait(lambda: not app.s.busy, what="the app to be idle again")


def test_hostile_websocket_messages_poison_nothing(app_server):
    """Huge numbers, NaN, wrong types, unknown elements and properties, and a flood, sent straight
    to the websocket: each is refused (the server's values unchanged), and new clients and valid
    updates keep working."""
    import msgspec
    import viser
    from websockets.sync.client import connect

    url, app = app_server
    ws_url = url.replace("http", "ws")
    before = {h.label: h.value for h in (app.g_seed, app.g_frame, app.g_mu, app.g_M, app.g_method, app.g_play)}
    hostile = [(app.g_seed, {"value": 2**64 - 1}), (app.g_seed, {"value": 1e20}), (app.g_frame, {"value": 1e300}),
               (app.g_frame, {"value": "abc"}), (app.g_frame, {"value": -5}), (app.g_mu, {"value": float("nan")}),
               (app.g_mu, {"value": float("inf")}), (app.g_M, {"value": [1, 2]}), (app.g_M, {"value": None}),
               (app.g_method, {"value": "magic"}), (app.g_method, {"value": 3}), (app.g_play, {"value": "yes"}),
               (app.g_mu, {"value": 100.0, "disabled": True}), (app.g_mu, {"label": "x"})]
    proto = [f"viser-v{viser.__version__}"]
    with connect(ws_url, subprotocols=proto, open_timeout=10, max_size=None) as ws:
        for handle, updates in hostile:
            ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": updates}))
        ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": "no-such-element", "updates": {"value": 1}}))
        for i in range(300):                                     # a flood of valid scrubbing
            ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": app.g_frame._impl.uuid,
                                            "updates": {"value": i % 100}}))
        time.sleep(1.0)
        assert _ws_client_works(ws_url)
        assert {h: v for h, v in before.items() if h != "Frame"} == {
            h.label: h.value for h in (app.g_seed, app.g_mu, app.g_M, app.g_method, app.g_play)}
        assert 0 <= app.g_frame.value <= app.s.n_frames - 1
    # a browser that connects now gets the page, and its valid model change still goes through
    from playwright.sync_api import sync_playwright

    n_new = 1 if app.s.model.N != 1 else 2
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--use-angle=swiftshader",
                                                                    "--enable-unsafe-swiftshader"])
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.goto(url)
        page.get_by_text("M (radial modes)", exact=True).first.wait_for(timeout=60000)
        box = page.get_by_label("N (angular order)")
        box.fill(str(n_new))
        box.press("Enter")
        _wait(lambda: app.s.model.N == n_new and not app.s.busy, what="the valid update from a new browser")
        browser.close()
    assert _ws_client_works(ws_url)


def test_a_tracks_file_opens_in_chromium_with_its_point_model_and_its_model_is_saved_for_run(tmp_path):
    """`membrane app TRACKS.npz --params hp.json` (the real heart phantom carried in tests/data, 4
    points, no images; hp.json the point model `membrane fit` writes for it): the page says there
    are no images, the membrane mesh and the markers are drawn, the point model is B (its predicted
    3-D positions in the scene, its line in the deflection plot, its metrics in the panel), every
    plot draws its lines; Fit, Undo and Export work, and "Save model" writes a parameters file
    that `membrane run --params` reads back to the same model."""
    if not os.path.exists(CHROMIUM):
        pytest.fail(f"{CHROMIUM} is missing: apt-get install chromium (.ci/run does)")
    import json

    from playwright.sync_api import sync_playwright

    from app.cli import app_model, build_parser, main
    from app.cli.options import point_params
    from app.session import Selection
    from app.viewer import serve

    tracks = Path(__file__).resolve().parents[2] / "data" / "heart-phantom" / "tracks.npz"
    hp = tmp_path / "hp.json"
    assert main(["fit", str(tracks), "--params-out", str(hp)]) == 0
    args = build_parser().parse_args(["app", str(tracks), "--params", str(hp)])
    path, model, n_meas = app_model(args)
    assert (model.M, model.N, n_meas) == (1, 1, 3)          # 4 points: 3 measured, one held out
    points = point_params(args)
    assert points is not None and points.n_markers == 4     # the point model, shown as B
    port = _free_port()
    server, app = serve(path, port=port, block=False, log=lambda *a: None, model=model,
                        selection=Selection(n_measurement=n_meas), save_dir=tmp_path, export_root=tmp_path / "ex",
                        b_points=points, b_source=str(hp))
    try:
        assert not app.s.has_images and app.frusta == [] and app.g_left is None
        assert app.b_model is not None and app.b_model.model is points
        with sync_playwright() as p:
            browser, page = _open_app(p, port)
            page.get_by_text("Images", exact=True).first.click()
            page.get_by_text("No images", exact=False).first.wait_for(timeout=30000)
            _plots_draw_their_lines(page, "a tracks file")
            # B: the point model's line (purple, dashed) in the deflection plot, its numbers in the panel
            _wait(lambda: dict(page.evaluate(_PLOT_PIXELS_JS)).get("deflection [mm]", {}).get("purple", 0) > 50,
                  what=lambda: f"B's line in the deflection plot: {dict(page.evaluate(_PLOT_PIXELS_JS))}")
            page.get_by_text("B (pinned)", exact=False).first.wait_for(timeout=30000)
            page.get_by_text("Compare (A/B)", exact=True).first.click()
            page.get_by_text("the point model of", exact=False).first.wait_for(timeout=30000)
            # the membrane, the markers and B's predicted 3-D positions of the frame shown are in the scene
            app.show(100)
            assert app.membrane is not None and len(app.mesh_vertices) > 100
            assert len(app.pc["predicted"].points) == 4
            np.testing.assert_allclose(app.pc["b_predicted"].points,
                                       (app.b_model.run.position_prior_mm[100] + app.s.frame.normal) * 1e-3, atol=1e-6)
            # Fit (the app's default objective), then Undo when it was applied
            before_fit = app.s.model
            page.get_by_text("Fit mu, d, noise and omega", exact=True).first.click()
            page.get_by_text("fitted in", exact=False).or_(page.get_by_text("not applied", exact=False)).first.wait_for(
                timeout=300000)
            _wait(lambda: not app.s.busy, timeout=60, what="the fit finished")
            err_before, err_after = app.s.fit_comparison
            assert app.s.current.metrics.held_out.mean <= err_before
            if app.s.model != before_fit:
                page.get_by_text("Undo fit", exact=True).first.click()
                _wait(lambda: app.s.model == before_fit and not app.s.busy, timeout=120, what="the previous model back")
            _plots_draw_their_lines(page, "a tracks file, after the fit")
            # Export: the playback of a tracks file (no images)
            page.get_by_text("Export", exact=True).first.click()
            page.get_by_text("Export playback", exact=True).first.click()
            _wait(lambda: app.last_export is not None, timeout=180, what="the export written")
            assert app.last_export["paths"]["html"].stat().st_size > 100_000
            page.get_by_text("Save model", exact=True).first.click()
            _wait(lambda: (tmp_path / "fitted.json").exists(), what="fitted.json written")
            browser.close()
    finally:
        server.stop()
    from app.pipeline import read_params

    assert read_params(tmp_path / "fitted.json") == app.s.model
    out = tmp_path / "res.npz"
    assert main(["run", str(tracks), "--params", str(tmp_path / "fitted.json"), "--n-measurement", "3",
                 "--out", str(out), "--smooth", "off"]) == 0
    res = np.load(out)
    assert json.loads(str(res["params_json"]))["M"] == 1 and res["prior_mm"].shape == (750, 4)


def test_a_foreign_recording_draws_its_plots_and_fits_in_chromium(tmp_path):
    """The shared development recording from a renderer that shares no code with ours (4 s, paper
    look), opened as `membrane app REC` opens it: every plot draws its lines paused, while playing
    and after a model change, and Fit with the app's default objective leaves the held-out markers
    one frame ahead no worse than before (a fit that predicts worse is shown, not applied), the
    truth scoring both."""
    from ...conftest import FOREIGN_DEV, need_shared

    need_shared(FOREIGN_DEV, "the foreign development recording (shared/data/foreign-paper-4s)")
    if not os.path.exists(CHROMIUM):
        pytest.fail(f"{CHROMIUM} is missing: apt-get install chromium (.ci/run does)")
    from playwright.sync_api import sync_playwright

    from app.cli import app_model, build_parser
    from app.session import Selection
    from app.viewer import serve

    path, model, n_meas = app_model(build_parser().parse_args(["app", str(FOREIGN_DEV)]))
    port = _free_port()
    server, app = serve(path, port=port, block=False, log=lambda *a: None, model=model,
                        selection=Selection(n_measurement=n_meas), export_root=tmp_path / "ex")
    try:
        assert app.s.has_images and app.s.truth_deflection is not None    # scored against the truth
        with sync_playwright() as p:
            browser, page = _open_app(p, port)
            _plots_draw_their_lines(page, "a foreign recording, paused")
            page.get_by_text("Play", exact=True).first.click()
            _wait(lambda: app.playing, what="playback started from the page")
            start = app.frame
            _wait(lambda: app.frame != start, what="frames advancing")
            _plots_draw_their_lines(page, "a foreign recording, playing")
            page.get_by_text("Play", exact=True).first.click()
            _wait(lambda: not app.playing, what="playback stopped")
            box = page.get_by_label("M (radial modes)")
            new_m = 2 if app.s.model.M != 2 else 3
            box.fill(str(new_m))
            box.press("Enter")
            _wait(lambda: app.s.model.M == new_m and not app.s.busy, timeout=120, what=f"the re-run with M = {new_m}")
            _plots_draw_their_lines(page, "a foreign recording, after a model change")
            page.get_by_text("Compare (A/B)", exact=True).first.click()
            page.get_by_text("Pin the current model as B", exact=True).first.click()
            _wait(lambda: app.b_model is not None, what="B pinned")
            _plots_draw_their_lines(page, "a foreign recording, with B pinned")
            page.get_by_text("Clear B", exact=True).first.click()
            _wait(lambda: app.b_model is None, what="B cleared")
            before = app.s.current.metrics.held_out.mean
            assert app.s.current.metrics.reference == "truth"
            page.get_by_text("Fit mu, d, noise and omega", exact=True).first.click()
            page.get_by_text("fitted in", exact=False).or_(page.get_by_text("not applied", exact=False)).first.wait_for(
                timeout=300000)
            _wait(lambda: not app.s.busy, timeout=60, what="the fit finished")
            err_before, err_after = app.s.fit_comparison
            assert err_before == pytest.approx(before)
            assert app.s.current.metrics.held_out.mean <= before         # applied only when it helped
            if err_after > err_before:
                assert app.s.pending_fit is not None and "not applied" in app.s.fit_status
            _plots_draw_their_lines(page, "a foreign recording, after the fit")
            browser.close()
    finally:
        server.stop()
