"""Sweeps on Dask: rows against `membrane run` + `membrane evaluate`, a killed worker, resume,
bad specs."""

import json
import os
import signal
import threading
import time

import pytest

from app.cli import main
from app.sweep import read_spec, run_sweep, sweep_tasks

from .._cli_data import write_synthetic_tracks

SPEC = """
inputs = ["*.npz"]
horizons_s = [0.05, 0.1]
skip_s = 1.0
n_measurement = 14
[grid]
M = [1, 2]
sigma_w = [0.1, 0.5, 2.0]
N = [0]
"""


@pytest.fixture(scope="module")
def client():
    from dask.distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0")
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


def _inputs(folder, F=200):
    for i, name in enumerate(("a.npz", "b.npz")):
        write_synthetic_tracks(folder / name, F=F, n=20, seed=i)
    (folder / "spec.toml").write_text(SPEC)
    return read_spec(folder / "spec.toml")


def _completions(out):
    log = out / "cache" / "completions.log"
    return log.read_text().split() if log.exists() else []


@pytest.mark.slow
def test_each_row_is_what_run_and_evaluate_give(tmp_path, client, capsys):
    spec = _inputs(tmp_path)
    rows = run_sweep(spec, tmp_path / "out", client=client, log=lambda *a: None)
    assert len(rows) == 12 and len({r["key"] for r in rows}) == 12
    assert {r["worker_pid"] for r in rows} != {os.getpid()}            # ran in the workers
    for r in rows:
        res, rep = tmp_path / f"r_{r['key']}.npz", tmp_path / f"rep_{r['key']}"
        assert main(["run", r["path"], "--out", str(res), "--M", str(r["param_M"]), "--N", "0", "--sigma-w",
                     str(r["param_sigma_w"]), "--n-measurement", "14", "--seed", "0", "--smooth", "off",
                     "--horizons", "0.05,0.1"]) == 0
        assert main(["evaluate", str(res), "--report", str(rep), "--skip", "1.0"]) == 0
        m = json.loads((rep / "metrics.json").read_text())
        for h in (0.05, 0.1):
            want = m["methods"]["estimator (augmented)"][f"{h:.4f}"]
            # evaluate re-runs the filter on the results' measurements, which are in the frame the results
            # report (the rim moved by the frame states, app.pipeline.reported_frame); the re-run's frame
            # states start again from zero, so it differs from the sweep's own run by about 1e-6 relative
            assert r[f"held_out_mean_{h:g}"] == pytest.approx(want["held_out"]["mean"], rel=1e-5)
            assert r[f"measurement_mean_{h:g}"] == pytest.approx(want["measurement"]["mean"], rel=1e-5)
    capsys.readouterr()


def test_a_killed_worker_costs_nothing_twice(tmp_path, client):
    spec = _inputs(tmp_path, F=1500)
    out = tmp_path / "out"
    result = {}
    th = threading.Thread(target=lambda: result.update(rows=run_sweep(spec, out, client=client, log=lambda *a: None)))
    th.start()
    t0 = time.time()
    while len(_completions(out)) < 2 and time.time() - t0 < 120:
        time.sleep(0.05)
    pids = client.run(os.getpid)
    victim = next(iter(pids.values()))
    os.kill(victim, signal.SIGKILL)                                   # a worker dies mid-sweep
    th.join(timeout=600)
    rows = result["rows"]
    keys = [t["key"] for t in sweep_tasks(spec)]
    assert sorted(r["key"] for r in rows) == sorted(keys)             # every task, no duplicates
    done = _completions(out)
    assert sorted(done) == sorted(keys)                               # each completed exactly once
    client.wait_for_workers(2, timeout=60)


def test_resume_recomputes_only_what_is_missing(tmp_path, client):
    spec = _inputs(tmp_path)
    out = tmp_path / "out"
    run_sweep(spec, out, client=client, log=lambda *a: None)
    assert len(_completions(out)) == 12
    cached = sorted((out / "cache").glob("*.json"))
    gone = cached[::2]
    for f in gone:
        f.unlink()
    rows = run_sweep(spec, out, client=client, log=lambda *a: None)
    done = _completions(out)
    assert len(done) == 12 + len(gone)                                 # only the deleted half ran again
    assert sorted(done[12:]) == sorted(f.stem for f in gone)
    assert len(rows) == 12 and len({r["key"] for r in rows}) == 12


@pytest.mark.parametrize("spec, match", [
    ('inputs = ["*.npz"]\n[grid]\ncolour = [1]\n', "colour: not a model option"),
    ('inputs = ["*.npz"]\n', "the sweep is empty"),
    ('inputs = ["*.npz"]\n[grid]\nM = []\n', "non-empty list"),
    ('inputs = ["nothing/*.npz"]\n[grid]\nM = [1]\n', "matches nothing"),
    ('inputs = ["*.npz"]\n[grid]\nmu = [-1.0]\n', "mu must be"),
    ('inputs = ["*.npz"]\nhorizons = [1]\n[grid]\nM = [1]\n', "unknown keys"),
    ('inputs = ["*.npz"\n', "not valid TOML"),
])
def test_a_bad_spec_is_refused_before_any_task(tmp_path, capsys, spec, match):
    write_synthetic_tracks(tmp_path / "a.npz", F=50, n=20)
    (tmp_path / "spec.toml").write_text(spec)
    assert main(["sweep", str(tmp_path / "spec.toml"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "spec.toml" in err and match in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("body, match", [
    ("horizons_s = 5", "horizons_s must be a non-empty list"),
    ("n_measurement = true", "n_measurement must be a positive integer"),
    ("seed = -1", "seed must be"),
])
def test_spec_types_are_checked(tmp_path, capsys, body, match):
    write_synthetic_tracks(tmp_path / "a.npz", F=50, n=20)
    (tmp_path / "spec.toml").write_text(f'inputs = ["a.npz"]\n{body}\n[grid]\nM = [1]\n')
    assert main(["sweep", str(tmp_path / "spec.toml"), "--out", str(tmp_path / "out")]) == 2
    assert match in capsys.readouterr().err


def test_an_accidental_huge_sweep_is_refused_at_once(tmp_path, capsys):
    write_synthetic_tracks(tmp_path / "a.npz", F=50, n=20)
    grid = "\n".join(f"{k} = [{', '.join(str(v) for v in vals)}]" for k, vals in (
        ("mu", [100 + i for i in range(100)]), ("d", [0.1 * (i + 1) for i in range(100)]),
        ("sigma_w", [0.1 * (i + 1) for i in range(100)])))
    (tmp_path / "spec.toml").write_text(f'inputs = ["a.npz"]\n[grid]\n{grid}\n[random]\nn = 1000000000\n')
    t0 = time.perf_counter()
    assert main(["sweep", str(tmp_path / "spec.toml"), "--out", str(tmp_path / "out")]) == 2
    assert time.perf_counter() - t0 < 2.0
    assert "--max-tasks" in capsys.readouterr().err


def test_a_bad_input_fails_alone_and_a_damaged_cache_row_runs_again(tmp_path, client):
    import numpy as np

    write_synthetic_tracks(tmp_path / "a.npz", F=300, n=20)
    np.savez(tmp_path / "b.npz")                                     # an empty archive among the inputs
    (tmp_path / "spec.toml").write_text('inputs = ["*.npz"]\nn_measurement = 12\nskip_s = 1.0\n[grid]\nM = [1]\nN = [0]\n')
    spec = read_spec(tmp_path / "spec.toml")
    logs = []
    rows = run_sweep(spec, tmp_path / "out", client=client, log=logs.append)
    by = {r["input"]: r for r in rows}
    assert "'t' missing" in by["b.npz"]["error"]
    assert "error" not in by["a.npz"] and by["a.npz"]["measurement_mean_0.05"] is not None
    assert any("failed" in m for m in logs)
    row_file = tmp_path / "out" / "cache" / f"{by['a.npz']['key']}.json"
    row_file.write_text("{not json")
    logs.clear()
    rows = run_sweep(spec, tmp_path / "out", client=client, log=logs.append)
    assert any("unreadable" in m and str(row_file) in m for m in logs)
    assert json.loads(row_file.read_text())["measurement_mean_0.05"] == by["a.npz"]["measurement_mean_0.05"]
