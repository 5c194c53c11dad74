"""``membrane app`` and ``membrane export`` (app/cli/serve.py): a bad port, host or busy port refused at
once, a session without truth, the export's files and its refusals."""

import numpy as np
import pytest

from app.cli import main


def _copy_without(src, dst, *names):
    import shutil

    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(*names))
    return dst


def test_app_session_without_truth(short_recording, tmp_path):
    from app.session import Selection, Session

    rec = _copy_without(short_recording, tmp_path / "notruth", "truth.npz")
    s = Session(rec, selection=Selection(n_measurement=24), log=lambda *a: None)
    assert s.truth_deflection is None and s.current.metrics.reference == "measured"
    v = s.frame_view(10)
    assert v.truth is None and np.isfinite(v.mesh_mean).all()


@pytest.mark.parametrize("argv, match", [
    (["app", "--port", "70000"], "a port is 1..65535"),
    (["app", "--port", "-1"], "a port is 1..65535"),
    (["app", "--port", "http"], "expected a port number"),
])
def test_app_refuses_a_bad_port_at_once(argv, match, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and match in capsys.readouterr().err


def test_app_refuses_a_bad_host_or_a_busy_port_before_tracking(capsys):
    import socket

    assert main(["app", "--host", "999.1.1.1"]) == 2
    assert "not an address of this machine" in capsys.readouterr().err
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert main(["app", "--port", str(port)]) == 2
        assert "another program serves on that port" in capsys.readouterr().err
    # an address that is not this machine's: said so, not blamed on a port
    assert main(["app", "--host", "8.8.8.8"]) == 2
    err = capsys.readouterr().err
    assert "not an address of this machine" in err and "port" not in err.split(":")[-1]


def test_export_writes_a_scene_file_and_an_offline_page_and_refuses_bad_input(short_recording, tmp_path, capsys):
    import base64
    import re

    for argv, match in (
        (["--out", str(short_recording / "exports")], "lies inside the input"),
        (["--out", str(tmp_path / "e"), "--every", "0"], "--every must be >= 1"),
        (["--out", str(tmp_path / "e"), "--exaggerate", "0.5"], "--exaggerate must be in"),
        (["--out", str(tmp_path / "e"), "--color-by", "curvature"], "--color-by must be one of"),
    ):
        assert main(["export", str(short_recording), *argv]) == 2
        assert match in capsys.readouterr().err
    assert not (short_recording / "exports").exists()
    out = tmp_path / "export"
    assert main(["export", str(short_recording), "--out", str(out), "--every", "10"]) == 0
    data = (out / "membrane.viser").read_bytes()
    html = (out / "index.html").read_text()
    # the page embeds exactly the scene file, for viser's client to play from disk
    embedded = re.search(r'__VISER_EMBED_DATA__="([A-Za-z0-9+/=]+)"', html).group(1)
    assert base64.b64decode(embedded) == data and len(data) > 10_000
    assert "frames" in capsys.readouterr().out


def test_sweep_refuses_an_unbounded_local_cluster_and_a_bad_scheduler_address(tmp_path, capsys):
    """Issue 25: --workers is bounded by the cores (each worker a process), and a scheduler address
    that is not one is named at once (an unreachable one after SCHEDULER_TIMEOUT_S)."""
    from ..._cli_data import write_synthetic_tracks

    write_synthetic_tracks(tmp_path / "a.npz", F=30, n=12)
    (tmp_path / "spec.toml").write_text('inputs = ["a.npz"]\nn_measurement = 8\n[grid]\nM = [1]\nN = [0]\n')
    assert main(["sweep", str(tmp_path / "spec.toml"), "--out", str(tmp_path / "o1"), "--workers", "1000"]) == 2
    err = capsys.readouterr().err
    assert "--workers 1000: at most 4 x the" in err and not (tmp_path / "o1").exists()
    assert main(["sweep", str(tmp_path / "spec.toml"), "--out", str(tmp_path / "o2"), "--scheduler", "bogus"]) == 2
    assert "--scheduler bogus: not a Dask scheduler's address" in capsys.readouterr().err


def test_app_refuses_a_point_model_of_other_markers_before_serving(tmp_path, capsys):
    """`membrane app TRACKS --params points.json` with a point model fitted to 5 markers, for tracks
    of 40: a clear error, exit code 2, and no port taken (the app is never served)."""
    import json
    import socket

    from estimator.points.model import PointModel
    from formats import save_tracks

    from ...conftest import synthetic_tracks

    tracks, *_ = synthetic_tracks(F=100, n=40)
    save_tracks(tmp_path / "tracks.npz", tracks)
    model = PointModel(dt_s=float(tracks.t[1] - tracks.t[0]), t0_s=0.0, f_cardiac_hz=0.9, f_resp_hz=None, n_tp=1,
                       n_tr=0, n_sb=0, measurement=(0, 1, 2), mean_mm=np.zeros(15),
                       basis=np.tile([0.0, 0.0, 1.0], 5)[:, None], residual_var_mm2=np.zeros(15),
                       ar=np.zeros((1, 0)), sigma_ar_mm=np.zeros(1), state0=np.array([[0.7, -0.4, 0.0]]),
                       sigma_theta=0.0, sigma_level=0.0, sigma_v_mm=1.0)
    (tmp_path / "points.json").write_text(model.to_json())
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert main(["app", str(tmp_path / "tracks.npz"), "--params", str(tmp_path / "points.json"),
                 "--port", str(port)]) == 2
    assert "the point model was fitted to 5 markers" in capsys.readouterr().err
    with socket.socket() as s:                              # the port is free again: nothing serves on it
        s.bind(("127.0.0.1", port))
    assert json.loads((tmp_path / "points.json").read_text())["kind"] == "points"
