"""The sample recording (app/sample.py): where it goes, generated once, a half-made folder refused."""

import json

import pytest

from app.sample import ensure_sample_recording, recordings_dir


def test_the_folder_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("MEMBRANE_RECORDINGS", str(tmp_path / "recs"))
    assert recordings_dir() == tmp_path / "recs"
    monkeypatch.delenv("MEMBRANE_RECORDINGS")
    assert recordings_dir().name == "recordings"


def test_generated_once_then_reused_and_a_half_made_folder_is_refused(tmp_path, validate_format, capsys):
    path = ensure_sample_recording(tmp_path / "sample", seconds=0.5)
    meta = json.loads((path / "recording.json").read_text())
    assert meta["frame_count"] == len(list((path / "left").glob("*.png"))) and meta["frame_count"] >= 30
    validate_format(path)
    stamp = (path / "recording.json").stat().st_mtime_ns
    assert ensure_sample_recording(tmp_path / "sample", seconds=0.5) == path
    assert (path / "recording.json").stat().st_mtime_ns == stamp                   # not generated again
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "left").mkdir()
    with pytest.raises(ValueError, match="holds no recording.json"):
        ensure_sample_recording(tmp_path / "half", seconds=0.5)


def test_an_interrupted_generation_leaves_no_half_made_sample(tmp_path, monkeypatch):
    """The sample is generated beside its folder and renamed when whole: a generation killed
    midway leaves only ``sample.partial``, which the next start removes before generating again;
    the sample itself is never half made."""
    from app import sample

    real = sample.simulate_recording

    def killed(out, **kw):
        (out / "left").mkdir(parents=True)
        (out / "left" / "000000.png").write_bytes(b"half")
        raise KeyboardInterrupt

    monkeypatch.setattr(sample, "simulate_recording", killed)
    with pytest.raises(KeyboardInterrupt):
        sample.ensure_sample_recording(tmp_path / "sample", seconds=0.5)
    assert not (tmp_path / "sample").exists() and (tmp_path / "sample.partial").is_dir()
    monkeypatch.setattr(sample, "simulate_recording", real)
    path = sample.ensure_sample_recording(tmp_path / "sample", seconds=0.5)
    assert (path / "recording.json").is_file() and not (tmp_path / "sample.partial").exists()
    assert (path / "left" / "000000.png").read_bytes() != b"half"
