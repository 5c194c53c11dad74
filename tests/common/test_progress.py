"""The commands' progress report: a tqdm bar on a terminal, plain lines into a log."""

import io

from common import progress as progress_mod
from common.progress import Progress


def test_into_a_log_a_line_at_the_start_at_most_one_every_10_s_and_one_at_the_end(monkeypatch):
    clock = iter([0.0, 0.0, 1.0, 2.0, 11.0, 12.0, 30.0, 30.0])
    monkeypatch.setattr(progress_mod.time, "perf_counter", lambda: next(clock))
    out = io.StringIO()
    report = Progress("run", stream=out)                       # a StringIO is not a terminal
    for done in (1, 2, 3, 4, 5, 10, 10):
        report(done, 10)
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    assert [ln.split()[2] for ln in lines] == ["(1/10)", "(4/10)", "(10/10)"]    # t = 0, 11 (>= 10 s on), end
    assert lines[-1].startswith("run") and "100.0%" in lines[-1]


def test_on_a_terminal_a_tqdm_bar_that_reaches_the_total():
    out = io.StringIO()
    report = Progress("track", stream=out, terminal=True)
    for done in range(0, 51, 10):
        report(done, 50)
    assert report._bar.n == 50 and report._bar.total == 50
    assert "track" in out.getvalue() and "50/50" in out.getvalue()
