"""The app following a live run: a real ``run_live`` publishing over ZeroMQ, the view subscribed;
what it draws is the newest message's (the reference), its status names the drops and the latency,
"Apply" asks the run for a model change that the stream then carries, and in Chromium the latency
plot draws its line."""

import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from app.live.loop import live_setup, run_live
from app.live.source import FrameQueue, ReplayTracks
from app.live.stream import Control, Publisher
from app.pipeline.plan import InputFacts, RunOptions, resolve_plan
from benchmarks.browser_probes import CHROMIUM
from benchmarks.browser_probes import PLOT_PIXELS_JS as _PLOT_PIXELS_JS
from benchmarks.browser_probes import free_port as _free_port
from tests.conftest import synthetic_tracks

ARTIFACTS = Path(__file__).resolve().parents[3] / "artifacts"


def _wait(cond, timeout=60.0, what="condition"):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def live_run(tmp_path):
    tracks = synthetic_tracks(F=72 * 12, n=16, seed=3)[0]
    plan = resolve_plan(RunOptions(), InputFacts.of(tracks, None))
    setup = live_setup(tracks, plan)
    addr, ctl = f"ipc://{tmp_path}/stream", f"ipc://{tmp_path}/control"
    pub, control = Publisher(addr), Control(ctl)
    q = FrameQueue(4)
    stop = threading.Event()
    out = {}
    th = threading.Thread(target=lambda: out.update(run=run_live(
        setup, ReplayTracks(tracks, q, speed=1.0), q, pub, horizons_s=(0.05, 0.1), control=control,
        should_stop=lambda: "SIGINT" if stop.is_set() else None, decisions="thread")), daemon=True)
    yield addr, ctl, th, stop, out, setup
    stop.set()
    th.join(30)
    pub.close(0)
    control.close()


def test_the_view_draws_the_newest_message_and_asks_for_a_model_change(live_run):
    import viser

    from app.viewer.live import LiveView

    addr, ctl, th, stop, out, setup = live_run
    server = viser.ViserServer(port=_free_port(), verbose=False)
    try:
        view = LiveView(server, addr, control=ctl)
        time.sleep(0.3)
        th.start()
        _wait(lambda: view.received > 100, what="100 frames received")
        view.drawing = False                          # (its own drawing paused: what it draws is this test's)
        time.sleep(0.2)
        view._drawn = -1
        assert view.draw()
        m = view.drawn
        got = np.asarray(view.clouds[1].points, float)
        want = np.asarray(m["position_mm"][1], float) * 1e-3
        assert got.shape == want.shape and np.abs(got - want).max() < 1e-4          # (float32 in metres)
        status = view.g_status.content
        assert "dropped **" in status and "latency capture to publish" in status and f"{len(m['points'])} points" in status
        assert view.sliders["sigma_v_mm"].value == pytest.approx(setup.config.sigma_v_mm)
        view.drawing = True
        view.sliders["sigma_v_mm"].value = 0.41
        assert view.apply() == {"sigma_v_mm": 0.41}
        _wait(lambda: view.latest["model"]["sigma_v_mm"] == 0.41, what="the stream carrying the new model")
        _wait(lambda: any("model changed at frame" in n for n in view.notices), what="the notice of the change")
        view.close()
    finally:
        server.stop()


@pytest.mark.slow
def test_the_live_view_in_chromium(live_run):
    if not os.path.exists(CHROMIUM):
        pytest.fail(f"{CHROMIUM} is missing: apt-get install chromium (.ci/run does)")
    from playwright.sync_api import sync_playwright

    from app.viewer.live import serve_live

    addr, ctl, th, stop, out, setup = live_run
    port = _free_port()
    server, view = serve_live(addr, control=ctl, port=port, block=False, log=lambda *a: None)
    try:
        th.start()
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=[
                "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-first-run"])
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.goto(f"http://127.0.0.1:{port}")
            page.wait_for_selector("canvas", timeout=60000)
            page.get_by_text("latency capture to publish", exact=False).first.wait_for(timeout=60000)
            page.get_by_text("dropped", exact=False).first.wait_for(timeout=10000)
            _wait(lambda: dict(page.evaluate(_PLOT_PIXELS_JS)).get("latency [ms]", {}).get("blue", 0) > 30,
                  what="the latency plot's line")
            _wait(lambda: dict(page.evaluate(_PLOT_PIXELS_JS)).get("deflection [mm]", {}).get("red", 0) > 30,
                  what="the deflection plot's line")
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "live_view.png"))
            browser.close()
    finally:
        view.close()
        server.stop()
