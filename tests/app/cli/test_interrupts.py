"""A folder of outputs is one unit, and signals end a command with its message and exit code
(issue 43): an interrupted simulate, export or evaluate leaves the old folder or nothing, never
a mix; SIGTERM is exit 143 and Ctrl-C 130, with no traceback."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from formats import load_results

from ..._cli_data import write_synthetic_tracks

REPO = Path(__file__).resolve().parents[3]


def _digests(folder):
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(Path(folder).rglob("*")) if p.is_file()}


def _siblings(path: Path):
    return sorted(p.name for p in path.parent.iterdir() if p.name.startswith(f".{path.name}."))


def _fail_on(monkeypatch, module: str, name: str, when, exc=KeyboardInterrupt):
    """``module.name`` raises ``exc`` on the call whose first argument satisfies ``when``."""
    import importlib

    mod = importlib.import_module(module)
    real = getattr(mod, name)

    def patched(path, *a, **kw):
        if when(Path(path)):
            raise exc()
        return real(path, *a, **kw)

    monkeypatch.setattr(mod, name, patched)


def test_an_interrupted_report_leaves_the_previous_report_whole(tmp_path, monkeypatch, capsys):
    """evaluate on 200 frames, then on 120 frames interrupted while writing report.md (after its
    results, metrics and figures): the report folder is the first one, byte for byte, with no
    partial sibling; run again, the report is the second one whole (its results, metrics and
    report agree on 120 frames)."""
    write_synthetic_tracks(tmp_path / "a.npz", F=200)
    write_synthetic_tracks(tmp_path / "b.npz", F=120, seed=1)
    rep = tmp_path / "rep"
    assert main(["evaluate", str(tmp_path / "a.npz"), "--report", str(rep), "--M", "1", "--N", "0", "--skip", "0.5"]) == 0
    before = _digests(rep)
    assert {"report.md", "metrics.json", "results.npz"} <= set(before)
    with monkeypatch.context() as m:
        _fail_on(m, "app.evaluation.report", "write_text_atomic", lambda p: p.name == "report.md")
        assert main(["evaluate", str(tmp_path / "b.npz"), "--report", str(rep), "--M", "1", "--N", "0", "--skip", "0.5"]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert _digests(rep) == before and _siblings(rep) == []
    assert main(["evaluate", str(tmp_path / "b.npz"), "--report", str(rep), "--M", "1", "--N", "0", "--skip", "0.5"]) == 0
    assert load_results(rep / "results.npz").t.size == 120
    assert json.loads((rep / "metrics.json").read_text())["frames"] == 120
    assert _siblings(rep) == [] and set(_digests(rep)) == set(before)


def test_a_failed_report_leaves_nothing_where_there_was_nothing(tmp_path, capsys):
    """An all-NaN truth is named before any writing (it failed inside matplotlib, leaving a report
    folder of results.npz only); the report folder is not made."""
    write_synthetic_tracks(tmp_path / "a.npz", F=120)
    rep = tmp_path / "rep"
    assert main(["run", str(tmp_path / "a.npz"), "--out", str(tmp_path / "r.npz"), "--M", "1", "--N", "0"]) == 0
    r = load_results(tmp_path / "r.npz")
    F, n = r.t.size, r.marker_xy_mm.shape[0]
    np.savez(tmp_path / "truth.npz", t=r.t, radius_mm=60.0, membrane_center_mm=np.zeros(3),
             membrane_normal=np.array([0.0, 0, 1]), membrane_x_axis=np.array([1.0, 0, 0]), marker_xy_mm=r.marker_xy_mm,
             position_mm=np.full((F, n, 3), np.nan), deflection_mm=np.full((F, n), np.nan),
             visible_left=np.zeros((F, n), bool), visible_right=np.zeros((F, n), bool))
    capsys.readouterr()
    assert main(["evaluate", str(tmp_path / "r.npz"), "--report", str(rep), "--truth", str(tmp_path / "truth.npz"),
                 "--skip", "0.5"]) == 2
    err = capsys.readouterr().err
    assert "truth.npz: the truth has no finite position" in err and "Traceback" not in err
    assert not rep.exists() and _siblings(rep) == []


@pytest.mark.slow
def test_an_interrupted_export_leaves_the_previous_export_whole(short_recording, tmp_path, monkeypatch, capsys):
    out = tmp_path / "x"
    assert main(["export", str(short_recording), "--out", str(out), "--every", "20"]) == 0
    before = _digests(out)
    with monkeypatch.context() as m:
        _fail_on(m, "formats", "write_text_atomic", lambda p: p.name == "index.html")
        assert main(["export", str(short_recording), "--out", str(out), "--every", "10"]) == 130
    assert _digests(out) == before and _siblings(out) == []


def _membrane(*args, cwd):
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())", *args],
                            cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(cond, timeout: float, what: str):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.slow
def test_sigterm_during_simulate_leaves_no_frames_and_a_new_simulate_is_whole(tmp_path):
    """The issue's case: SIGTERM while simulate writes its frames exits 143 without a traceback
    and leaves no folder (it left 176 frame pairs and no recording.json); a shorter simulate into
    the same place then makes a recording whose frames are its own."""
    from vision.recording import Recording

    out = tmp_path / "D"
    proc = _membrane("simulate", "--seconds", "3", "--out", str(out), "--workers", "1", cwd=tmp_path)

    def frames_being_written():
        parts = [p / "left" for p in tmp_path.iterdir() if p.name.startswith(".D.partial-")]
        return any(p.is_dir() and len(list(p.glob("*.png"))) >= 10 for p in parts)

    _wait_for(lambda: frames_being_written() or proc.poll() is not None, 120, "frames to be written")
    assert proc.poll() is None, "simulate ended before it could be interrupted"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert "Traceback" not in err and "Exception ignored" not in err
    assert not out.exists() and _siblings(out) == []
    proc = _membrane("simulate", "--seconds", "0.5", "--out", str(out), "--workers", "1", cwd=tmp_path)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    rec = Recording(out)
    assert rec.n_frames == len(list((out / "left").glob("*.png"))) == 36


def test_a_swap_killed_between_its_renames_gives_the_old_folder_back(tmp_path):
    """A process killed after moving the old folder aside and before moving the new one in left
    only `.rep.replaced-*`: the next command puts the old folder back before it starts (and a
    stale partial is removed), so an interruption never loses the old folder."""
    from app.cli.outputs import REPORT_FILES, folder_written_whole

    aside = tmp_path / ".rep.replaced-abc"
    aside.mkdir()
    (aside / "report.md").write_text("old")
    partial = tmp_path / ".rep.partial-xyz"
    partial.mkdir()
    (partial / "report.md").write_text("half")
    with pytest.raises(KeyboardInterrupt):
        with folder_written_whole(tmp_path / "rep", "--report", ours=REPORT_FILES) as tmp:
            (tmp / "report.md").write_text("new, interrupted")
            raise KeyboardInterrupt
    assert (tmp_path / "rep" / "report.md").read_text() == "old" and _siblings(tmp_path / "rep") == []
    with folder_written_whole(tmp_path / "rep", "--report", ours=REPORT_FILES) as tmp:
        (tmp / "report.md").write_text("new")
    assert (tmp_path / "rep" / "report.md").read_text() == "new" and _siblings(tmp_path / "rep") == []
