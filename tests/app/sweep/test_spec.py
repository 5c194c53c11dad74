"""The sweep spec (app/sweep/spec.py): bad specs and types refused before any task, a huge sweep at once."""

import time

import pytest

from app.cli import main

from ..._cli_data import write_synthetic_tracks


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
