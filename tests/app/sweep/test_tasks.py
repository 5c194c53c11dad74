"""A sweep's tasks and cached rows (app/sweep/tasks.py): a killed worker costs nothing twice, a resume
recomputes only what is missing, a bad input fails alone and a damaged cached row runs again."""

import json
import os
import signal
import threading
import time

from app.sweep import read_spec, run_sweep, sweep_tasks

from ..._cli_data import write_synthetic_tracks
from .sweep_data import _completions, _inputs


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


def test_a_task_rerun_after_its_worker_died_mid_write_is_cached_and_counted_once(tmp_path):
    """The two moments a worker can die inside the cache's write, replayed without Dask: after
    its claim but before its row (the re-run writes the row and counts), and after its row but
    before its completion line (the re-run keeps that row, not counted, and logs the completion
    once). Every task ends with one row and one completion."""
    from app.sweep.tasks import _cache_row

    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "a.json.claim").write_text("")                       # died before its row
    out = _cache_row(cache, {"key": "a", "value": 1})
    assert out["counted"] and json.loads((cache / "a.json").read_text())["value"] == 1
    (cache / "b.json.claim").write_text("")                       # died before its completion line
    (cache / "b.json").write_text(json.dumps({"key": "b", "value": 2}))
    out = _cache_row(cache, {"key": "b", "value": 3})
    assert not out["counted"] and out["value"] == 2                # the row that was there
    again = _cache_row(cache, {"key": "b", "value": 4})           # a third run of b: nothing more logged
    assert not again["counted"]
    assert sorted(_completions(tmp_path)) == ["a", "b"]
    _cache_row(cache, {"key": "c", "value": 5})
    assert sorted(_completions(tmp_path)) == ["a", "b", "c"]


def test_a_swept_mu_is_run_as_given(tmp_path, monkeypatch):
    """A setting that sets mu runs that mu: the identification of mu at the acquisition is off for
    it (estimator.online.material.identify_mu, as the acquisition calls it, is never called), and on for a setting that leaves mu alone
    (8 s of tracks: the acquisitions look for it, the provisional one at 3 s and the final at 6 s)."""
    from app.sweep import read_spec, run_task, sweep_tasks
    from estimator.online import acquisition

    from ..._cli_data import write_synthetic_tracks

    write_synthetic_tracks(tmp_path / "a.npz", F=600, n=20, seed=0)
    (tmp_path / "spec.toml").write_text('inputs = ["*.npz"]\nhorizons_s = [0.05]\nskip_s = 1.0\n'
                                        'n_measurement = 14\n[grid]\nmu = [3000.0]\n')
    (tmp_path / "spec_d.toml").write_text('inputs = ["*.npz"]\nhorizons_s = [0.05]\nskip_s = 1.0\n'
                                          'n_measurement = 14\n[grid]\nd = [0.1]\n')
    calls = []
    real = acquisition.identify_mu
    monkeypatch.setattr(acquisition, "identify_mu", lambda *a, **k: calls.append(1) or real(*a, **k))
    for name, want in (("spec.toml", 0), ("spec_d.toml", 2)):
        calls.clear()
        spec = read_spec(tmp_path / name)
        cache = tmp_path / f"cache_{name}"
        cache.mkdir()
        row, = [run_task(t, spec, str(cache)) for t in sweep_tasks(spec)]
        assert not row.get("error"), row
        assert len(calls) == want, name
