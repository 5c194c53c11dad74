"""``membrane calibrate`` (app/cli/data.py): a broken calibration file repaired with --force."""

from app.cli import main


def test_calibrate_force_repairs_a_broken_calibration_file(short_recording, tmp_path, capsys):
    import shutil

    rec = tmp_path / "rec"
    shutil.copytree(short_recording, rec)
    (rec / "calibration.yaml").write_text("garbage: [\n")
    assert main(["run", str(rec), "--out", str(tmp_path / "r.npz")]) == 2
    assert "cannot be parsed" in capsys.readouterr().err
    assert main(["calibrate", str(rec)]) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["calibrate", str(rec), "--force"]) == 0
    assert main(["run", str(rec), "--out", str(tmp_path / "r.npz")]) == 0
