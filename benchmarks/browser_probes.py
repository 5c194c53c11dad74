"""What the browser checks read from the app's page (Chromium through Playwright): shared by the
browser tests (tests/app/viewer/test_app.py) and benchmarks/app_plots_chromium.py."""

import socket

#: Debian's Chromium (.ci/run installs it).
CHROMIUM = "/usr/bin/chromium"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: Per uPlot canvas: its title and its count of pixels by colour class (the lines' strokes).
PLOT_PIXELS_JS = """() => Array.from(document.querySelectorAll('.uplot')).map(u => {
  const title = (u.querySelector('.u-title') || {}).textContent || '';
  const c = u.querySelector('canvas'); const n = {blue: 0, red: 0, purple: 0, black: 0, yellow: 0};
  if (!c || !c.width || !c.height) return [title, n];   // being laid out again: nothing drawn yet
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  for (let i = 0; i < d.length; i += 4) { const r = d[i], g = d[i + 1], b = d[i + 2]; if (d[i + 3] < 50) continue;
    if (r > 200 && g > 160 && b < 90) n.yellow++;
    else if (b > 150 && r < 100 && g < 100) n.blue++; else if (r > 150 && g < 100 && b < 100) n.red++;
    else if (r > 100 && b > 100 && g < 80) n.purple++; else if (r < 60 && g < 60 && b < 60) n.black++; }
  return [title, n]; })"""


#: Per uPlot chart viser's client registered: its title and its x scale's bounds (null bounds draw nothing).
X_SCALES_JS = """() => Object.values((window.__viserTestpoints || {}).uplots || {}).map(v => [
  (v.chart.root.querySelector('.u-title') || {}).textContent || '', v.chart.scales.x.min, v.chart.scales.x.max])"""
