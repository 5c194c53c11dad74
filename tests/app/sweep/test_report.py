"""A sweep's tables and report (app/sweep/report.py) from rows whose best settings are known by
construction: the CSV read back by the csv module, Parquet by pyarrow, the report's choices."""

import csv
from pathlib import Path

import pytest

from app.sweep import SweepSpec, write_sweep_report, write_tables


def _rows():
    rows = []
    for path in ("g1/a.npz", "g1/b.npz"):
        for sw, err in ((0.1, 0.30), (0.5, 0.10), (2.0, 0.20)):
            bump = 0.05 if path.endswith("b.npz") else 0.0
            rows.append({"input": Path(path).name, "path": path, "param_sigma_w": sw,
                         "held_out_mean_0.05": err + bump, "runtime_s": 1.0, "counted": True})
    rows.append({"input": "c.npz", "path": "g2/c.npz", "param_sigma_w": 0.1, "error": "ValueError: empty | file",
                 "counted": False})
    return rows


def test_tables_hold_every_row_and_column(tmp_path):
    rows = _rows()
    csv_path, parquet_path = write_tables(rows, tmp_path)
    with open(csv_path, newline="") as f:
        back = list(csv.DictReader(f))
    assert len(back) == len(rows) and "counted" not in back[0]
    assert [float(r["held_out_mean_0.05"]) for r in back[:3]] == [0.30, 0.10, 0.20]
    assert back[-1]["held_out_mean_0.05"] == "" and back[-1]["error"].startswith("ValueError")
    if parquet_path is not None:
        pq = pytest.importorskip("pyarrow.parquet")
        table = pq.read_table(parquet_path).to_pylist()
        assert len(table) == len(rows) and table[1]["param_sigma_w"] == 0.5


def test_the_report_names_the_best_setting_the_ranking_and_the_failures(tmp_path):
    spec = SweepSpec(path=tmp_path / "spec.toml", inputs=(Path("a"), Path("b"), Path("c")),
                     settings=({"sigma_w": 0.1}, {"sigma_w": 0.5}, {"sigma_w": 2.0}), horizons_s=(0.05,))
    text = write_sweep_report(_rows(), spec, tmp_path).read_text()
    assert "| a.npz | sigma_w=0.5 | 0.1000 | 0.3000 |" in text
    assert "| b.npz | sigma_w=0.5 | 0.1500 | 0.3500 |" in text
    ranking = text.split("## Ranking")[1]
    assert ranking.index("sigma_w=0.5") < ranking.index("sigma_w=2.0") < ranking.index("sigma_w=0.1")
    assert "| 1 | sigma_w=0.5 | 1.00 | 0.1250 |" in ranking
    assert "## Failed tasks (1)" in text and "empty / file" in text
    assert (tmp_path / "sensitivity_sigma_w.png").read_bytes()[:4] == b"\x89PNG"
