"""Do the app's plots draw in a real browser, model change after model change?

    python benchmarks/app_plots_chromium.py [REC] [--pages 8] [--changes 2]

Opens the app on REC (default: the sample recording) in Debian's Chromium (Playwright,
software WebGL), page after page, each with a second tab on the same state. On each page it
changes N back and forth, and after each change it counts the deflection plot's blue pixels
(the prior's line) for up to 10 s. It reports how many changes drew nothing. When one does, it
prints the charts' x and y scales.

This is the check that found the x scale with null bounds: 2 of 28 changes drew nothing before
the plots got a fixed x range, and 0 of 48 after.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.viewer import serve  # noqa: E402
from benchmarks.browser_probes import CHROMIUM, PLOT_PIXELS_JS, X_SCALES_JS, free_port  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recording", nargs="?")
    ap.add_argument("--pages", type=int, default=8)
    ap.add_argument("--changes", type=int, default=2, help="model changes per page")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    port = free_port()
    server, app = serve(args.recording, port=port, block=False, log=lambda *a: None, export_root="/tmp/plots-exports")
    url = f"http://127.0.0.1:{port}"
    failures = total = 0
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=[
                "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-first-run"])
            for page_no in range(args.pages):
                page = browser.new_page(viewport={"width": 1400, "height": 900})
                page.goto(url)
                page.wait_for_selector("canvas", timeout=60000)
                other = browser.new_page(viewport={"width": 1000, "height": 800})
                other.goto(url)
                other.wait_for_selector("canvas", timeout=60000)
                page.get_by_text("model ready", exact=False).first.wait_for(timeout=60000)
                for _ in range(args.changes):
                    n = 1 if app.s.model.N != 1 else 2
                    box = page.get_by_label("N (angular order)")
                    box.fill(str(n))
                    box.press("Enter")
                    t0 = time.time()
                    while not (app.s.model.N == n and not app.s.busy) and time.time() - t0 < 120:
                        time.sleep(0.1)
                    drawn = False
                    t0 = time.time()
                    while time.time() - t0 < 10 and not drawn:
                        drawn = dict(page.evaluate(PLOT_PIXELS_JS)).get("deflection [mm]", {}).get("blue", 0) > 50
                        time.sleep(0.1)
                    total += 1
                    if not drawn:
                        failures += 1
                        print(f"page {page_no}, N = {n}: the deflection plot drew nothing in 10 s; x scales "
                              f"{json.dumps(page.evaluate(X_SCALES_JS))}", flush=True)
                page.close()
                other.close()
            browser.close()
    finally:
        server.stop()
    print(f"{failures} of {total} model changes drew nothing in the deflection plot within 10 s "
          f"({args.pages} pages, {args.changes} changes each)")


if __name__ == "__main__":
    main()
