"""The sweep on Dask (app/sweep/runner.py): each row is what membrane run and membrane evaluate give."""

import json
import os

import pytest

from app.cli import main
from app.sweep import run_sweep

from .sweep_data import _inputs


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
            # states start again from zero, so its posteriors differ from the sweep's own run by about 1e-6
            # relative. These runs are never locked (2.8 s, shorter than the acquisition), so every
            # prediction ahead combines the filter's and the fallback's by their past errors
            # (estimator.run.horizon.safe_ahead), differences of nearby predictions: they carry that 1e-6
            # into the scores as 1e-6 to 1.2e-5 relative (measured over the 12 rows)
            assert r[f"held_out_mean_{h:g}"] == pytest.approx(want["held_out"]["mean"], rel=1e-4)
            assert r[f"measurement_mean_{h:g}"] == pytest.approx(want["measurement"]["mean"], rel=1e-4)
    capsys.readouterr()
