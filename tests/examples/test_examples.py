"""The examples run, and say what their docstrings promise: stepping the estimator predicts a held-out
marker of a closed-form membrane motion, a fit recovers the material it was drawn with, and the
predictions read from a results file are the file's (numpy's own reader is the reference)."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from estimator import MembraneConfig, ModelParams
from estimator.model.simulate import sample_model
from formats import MembraneFrame, Tracks, save_tracks

from ..conftest import synthetic_tracks

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _example(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_example_has_a_title_and_a_typed_main():
    scripts = sorted(EXAMPLES.glob("*.py"))
    assert len(scripts) >= 3
    for p in scripts:
        mod = _example(p.stem)
        assert mod.__doc__ and mod.__doc__.splitlines()[0].strip(), p
        assert callable(mod.main) and mod.main.__annotations__.get("return") is not None, p


def test_stepping_the_estimator_predicts_a_held_out_marker(tmp_path, capsys):
    tracks, frame, xy, u = synthetic_tracks(F=72 * 10, n=12)
    save_tracks(tmp_path / "t.npz", tracks)
    out = _example("01_step_the_estimator").main(tmp_path / "t.npz", lead_s=0.1, n_measurement=11)
    late = slice(72 * 7, None)                                 # after the acquisition's start-up
    held = 11
    t = tracks.t
    # a 5 mm motion (3.5 mm rms) predicted at a marker the filter never sees: one frame ahead within
    # 0.25 mm of the truth on average, and 0.1 s ahead within a third of the truth's own change
    assert np.nanmean(np.abs(out[late, 0] - u[late, held])) < 0.25
    k = np.flatnonzero((t >= 7.0) & (t + 0.1 <= t[-1]))
    later = np.interp(t[k] + 0.1, t, u[:, held])
    assert np.mean(np.abs(out[k, 1] - later)) < np.mean(np.abs(u[k, held] - later)) / 3
    assert "cardiac 0.9" in capsys.readouterr().out          # the tracked fundamental of the 0.9 Hz motion


def test_the_fit_recovers_the_material_it_was_drawn_with(tmp_path):
    rng = np.random.default_rng(5)
    n = 16
    r, phi = 60 * np.sqrt(rng.uniform(0.02, 0.8, n)), rng.uniform(-np.pi, np.pi, n)
    truth = ModelParams(M=1, N=1, n_tp=2, omega=2 * np.pi * 1.1, mu=1500.0, sigma_w=0.5, sigma_v_mm=0.1)
    cfg = MembraneConfig.from_model(truth, marker_r_mm=r, marker_phi=phi, radius_mm=60.0,
                                    measurement=tuple(range(n)))
    t = np.arange(72 * 14) / 72
    measured, _ = sample_model(cfg, t, rng=rng, missing=0.4)
    frame = MembraneFrame.from_plane([0.0, 0.0, 300.0], [0.0, 0.0, -1.0], 60.0)
    xy = np.column_stack([r * np.cos(phi), r * np.sin(phi)])
    pos = frame.to_world(np.broadcast_to(xy, (t.size, n, 2)), np.nan_to_num(measured))
    pos[np.isnan(measured)] = np.nan
    save_tracks(tmp_path / "m.npz", Tracks(t, pos, frame))
    out = _example("02_fit_and_predict").main(tmp_path / "m.npz", train_until=10.0, max_evaluations=80,
                                              start=truth.replace(mu=800.0, sigma_w=1.2, sigma_v_mm=0.25))
    assert out["values"]["mu"] == pytest.approx(1500.0, rel=0.1)
    assert out["values"]["sigma_v_mm"] == pytest.approx(0.1, rel=0.25)
    assert out["errors_mm"]["fitted"] < out["errors_mm"]["start"]


def test_the_predictions_read_are_the_results_files(tmp_path):
    from app.cli import main as membrane

    tracks, _, _, _ = synthetic_tracks(F=72 * 5, n=12)
    save_tracks(tmp_path / "t.npz", tracks)
    assert membrane(["run", str(tmp_path / "t.npz"), "--out", str(tmp_path / "r.npz"), "--horizons", "0.05,0.1",
                     "--smooth", "off"]) == 0
    msgs = _example("03_read_predictions").main(tmp_path / "r.npz", marker=3, every=50)
    raw = np.load(tmp_path / "r.npz")
    assert [m["frame"] for m in msgs] == list(range(0, raw["t"].size, 50))
    for m in msgs:
        k = m["frame"]
        assert m["locked"] == bool(raw["locked"][k]) and m["t_s"] == raw["t"][k]
        for i, a in enumerate(m["ahead"]):
            assert a["lead_s"] == raw["horizons_s"][i]
            np.testing.assert_equal(a["mm"], raw["ahead_mm"][i, k, 3])
            np.testing.assert_equal(a["std_mm"], raw["ahead_std_mm"][i, k, 3])
    with pytest.raises(ValueError, match="markers 0 .. 11"):
        _example("03_read_predictions").main(tmp_path / "r.npz", marker=12)


def test_a_controller_follows_the_live_stream(tmp_path):
    """The example subscribes to a real ``membrane live`` and its position at an instant is the
    messages' horizons interpolated there (the message itself is the reference)."""
    import socket
    import subprocess
    import sys
    import threading

    tracks, _, _, _ = synthetic_tracks(F=72 * 6, n=12)
    save_tracks(tmp_path / "t.npz", tracks)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        addr = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    ex = _example("04_follow_a_live_stream")
    out = {}
    th = threading.Thread(target=lambda: out.update(ex.main(addr, point=2, frames=10_000, timeout_s=120)))
    th.start()
    proc = subprocess.run([sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())", "live",
                           str(tmp_path / "t.npz"), "--replay", "--speed", "3", "--publish", addr,
                           "--horizons", "0.05,0.1,0.2"], capture_output=True, text=True, timeout=240)
    th.join(60)
    assert proc.returncode == 0, proc.stderr
    assert out["end"]["reason"] == "end of recording" and len(out["ages_s"]) == out["end"]["frames"]
    assert all(a > 0 for a in out["ages_s"])
    msg = {"locked": True, "t_s": 1.0, "t_capture_s": 100.0, "t_target_s": [1.05, 1.1, 1.2],
           "position_mm": [[[0, 0, 0]] * 3, [[1, 2, 3]] * 3, [[3, 2, 1]] * 3]}
    np.testing.assert_allclose(ex.where_at(msg, 2, 100.075), [0.5, 1.0, 1.5])
    np.testing.assert_allclose(ex.where_at(msg, 0, 100.15), [2.0, 2.0, 2.0])
    assert ex.where_at(msg, 0, 100.3) is None and ex.where_at({**msg, "locked": False}, 0, 100.075) is None
