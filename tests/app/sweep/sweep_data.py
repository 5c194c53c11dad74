"""The sweep tests' inputs: two synthetic tracks files and a spec of six settings."""

from app.sweep import read_spec

from ..._cli_data import write_synthetic_tracks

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


def _inputs(folder, F=200):
    for i, name in enumerate(("a.npz", "b.npz")):
        write_synthetic_tracks(folder / name, F=F, n=20, seed=i)
    (folder / "spec.toml").write_text(SPEC)
    return read_spec(folder / "spec.toml")


def _completions(out):
    log = out / "cache" / "completions.log"
    return log.read_text().split() if log.exists() else []
