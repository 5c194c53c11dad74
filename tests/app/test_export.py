"""The playback export (app/export.py): the files a headless app records for a tracks file, and the
offline page drawing the membrane while it plays in Chromium."""

import os

import numpy as np
import pytest

from benchmarks.browser_probes import CHROMIUM


def test_an_export_of_tracks_writes_the_scene_the_page_and_every_nth_frame(tmp_path):
    from app.export import export_playback
    from app.session import Selection, Session
    from estimator import ModelParams

    from .._cli_data import write_synthetic_tracks

    write_synthetic_tracks(tmp_path / "t.npz", F=120, n=20, seed=1)
    session = Session(tmp_path / "t.npz", ModelParams(M=1, N=1, frequency="fixed"), Selection(n_measurement=14),
                      log=lambda *a: None)
    out = export_playback(session, tmp_path / "exp", every=10)
    assert out["frames"] == 12                                  # frames 0, 10, ..., 110
    p = out["paths"]
    assert p["viser"].stat().st_size > 1000 and p["html"].read_text().lstrip().lower().startswith("<!doctype html")
    assert not session.listeners                                 # the export's app has left the session
    with pytest.raises(ValueError, match="--every must be a whole number"):
        export_playback(session, tmp_path / "exp2", every=0)


@pytest.mark.slow
def test_the_exported_page_draws_the_membrane_while_it_plays(short_recording, tmp_path):
    """`membrane export`'s index.html opened offline in Chromium, sampled 30 times while it plays:
    the membrane (non-white pixels filling the middle of the view, not only its markers) is drawn
    in every sample past the playback's first instant (issue 24). The export updates the membrane's
    surface in place (a re-sent coloured mesh was missing in about a quarter of the samples)."""
    if not os.path.exists(CHROMIUM):
        pytest.fail(f"{CHROMIUM} is missing: apt-get install chromium (.ci/run does)")
    import io

    from PIL import Image
    from playwright.sync_api import sync_playwright

    from app.cli import main

    out = tmp_path / "export"
    assert main(["export", str(short_recording), "--out", str(out)]) == 0
    samples = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=[
            "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-first-run"])
        page = browser.new_page(viewport={"width": 1000, "height": 800})
        page.goto((out / "index.html").as_uri())
        page.wait_for_selector("canvas", timeout=60000)
        page.wait_for_timeout(5000)
        for _ in range(30):
            img = np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB")).astype(int)
            middle = img[270:430, 410:590]                         # the membrane's disc in the default view
            times = page.evaluate("() => Array.from(document.querySelectorAll('input')).map(e => e.value)")
            samples.append((int((middle.min(axis=2) < 215).sum()), times[1] if len(times) > 1 else ""))
            page.wait_for_timeout(370)
        browser.close()
    drawn = [n > 0.3 * middle.shape[0] * middle.shape[1] for n, _ in samples]
    start = [tv in ("0", "0.0") for _, tv in samples]
    mid = [d for d, st in zip(drawn, start) if not st]
    assert len(mid) >= 20, samples
    assert all(mid), f"the membrane in {sum(mid)} of {len(mid)} samples: {samples}"
