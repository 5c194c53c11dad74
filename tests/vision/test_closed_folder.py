"""A recording is a closed folder (issue 43): every path of its recording.json resolves, after
symlinks, inside the recording's folder, and nothing outside it is opened because of it. The files
opened are traced: Python's audit events (open, numpy's readers through it) and OpenCV's readers
(imread, VideoCapture, FileStorage), patched."""

import json
import os
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from formats import RecordingError
from vision.recording import Recording

from .test_recording import make_recording


class OpenTrace:
    """The files opened while active: Python's ``open`` audit event and OpenCV's readers."""

    def __init__(self, monkeypatch):
        self.paths: list[str] = []
        self.active = False
        sys.addaudithook(self._hook)          # (a hook cannot be removed: it records only while active)
        for name in ("imread", "VideoCapture", "FileStorage"):
            real = getattr(cv2, name)

            def traced(path, *a, _real=real, **kw):
                if self.active and isinstance(path, (str, os.PathLike)):
                    self.paths.append(os.fspath(path))
                return _real(path, *a, **kw)

            monkeypatch.setattr(cv2, name, traced)

    def _hook(self, event, args):
        if self.active and event == "open" and args and isinstance(args[0], (str, bytes, os.PathLike)):
            p = args[0]
            self.paths.append(os.fsdecode(p) if not isinstance(p, os.PathLike) else os.fspath(p))

    def __enter__(self):
        self.active = True
        return self

    def __exit__(self, *exc):
        self.active = False

    def outside(self, root: Path, watched) -> list[str]:
        """The files opened that lie in one of ``watched`` (folders or files) but not in ``root``."""
        real_root = os.path.realpath(root)
        out = []
        for p in self.paths:
            real = os.path.realpath(p)
            if os.path.commonpath([real_root, real]) == real_root:
                continue
            if any(real == os.path.realpath(w) or real.startswith(os.path.realpath(w) + os.sep) for w in watched):
                out.append(p)
        return out


def _open_everything(root):
    """What the commands read of a recording: its frames, timestamps, calibration, truth, pairs."""
    rec = Recording(root)
    for k in range(rec.n_frames):
        rec.frame(k)
    rec.truth                                                  # noqa: B018 - read on access
    rec.calibration_pairs()
    rec.close()


def _rewrite(root, **changes):
    meta = json.loads((root / "recording.json").read_text())
    meta.update(changes)
    (root / "recording.json").write_text(json.dumps(meta))


@pytest.fixture
def layout(tmp_path):
    """A recording ``deep/a/b/rec`` and, outside it, another recording's frames, a timestamps
    file and a calibration (all readable: the old reader opened them)."""
    rec = make_recording(tmp_path / "deep" / "a" / "b" / "rec", n=3)
    other = make_recording(tmp_path / "other", n=3)
    (tmp_path / "tsx.csv").write_text("0\n0.01\n0.02\n")
    return rec, other, tmp_path


CASES = [
    ("left", lambda o, t: str(o / "left" / "%06d.png"), "'left'", "absolute path"),
    ("timestamps", lambda o, t: "../../../../tsx.csv", "'timestamps'", "outside the recording's folder"),
    ("calibration", lambda o, t: str(o / "calibration.yaml"), "'calibration'", "absolute path"),
    ("calibration", lambda o, t: "../../../../other/calibration.yaml", "'calibration'", "outside"),
    ("left", lambda o, t: "../../../../../../../../etc/passwd", "'left'", "outside"),
    ("calibration", lambda o, t: "../../../../../../../../etc/hostname", "'calibration'", "outside"),
    ("right", lambda o, t: "../../../../other/right/%06d.png", "'right'", "outside"),
]


@pytest.mark.parametrize("key, value, names, why", CASES)
def test_a_path_out_of_the_recording_is_refused_and_not_opened(layout, monkeypatch, key, value, names, why):
    rec, other, top = layout
    path = value(other, top)
    _rewrite(rec, **{key: path})
    trace = OpenTrace(monkeypatch)
    with trace, pytest.raises(RecordingError) as e:
        _open_everything(rec)
    msg = str(e.value)
    assert names in msg and path in msg and why in msg and "recording.json" in msg
    assert trace.outside(rec, [top, "/etc"]) == []


def test_a_symlink_out_of_the_recording_is_refused(layout, monkeypatch):
    """Frames behind a symlinked folder, a symlinked calibration, truth or chessboard pair: each
    resolves outside, each is refused naming what it is, none is opened."""
    rec, other, top = layout
    shutil.rmtree(rec / "left")
    (rec / "left").symlink_to(other / "left")
    trace = OpenTrace(monkeypatch)
    with trace, pytest.raises(RecordingError, match=r"'left' = 'left/%06d.png' resolves to .*outside"):
        _open_everything(rec)
    (rec / "left").unlink()
    shutil.copytree(other / "left", rec / "left")
    (rec / "calibration.yaml").unlink()
    (rec / "calibration.yaml").symlink_to(other / "calibration.yaml")
    with trace, pytest.raises(RecordingError, match="'calibration' = 'calibration.yaml' resolves to .*outside"):
        _open_everything(rec)
    (rec / "calibration.yaml").unlink()
    shutil.copy(other / "calibration.yaml", rec / "calibration.yaml")
    np.savez(top / "secret.npz", t=np.arange(3.0))
    (rec / "truth.npz").symlink_to(top / "secret.npz")
    with trace, pytest.raises(RecordingError, match="truth.npz resolves to .*outside"):
        _open_everything(rec)
    (rec / "truth.npz").unlink()
    (top / "pairs").mkdir()
    cv2.imwrite(str(top / "pairs" / "left_00.png"), np.zeros((48, 64), np.uint8))
    cv2.imwrite(str(top / "pairs" / "right_00.png"), np.zeros((48, 64), np.uint8))
    (rec / "calibration").symlink_to(top / "pairs")
    with trace, pytest.raises(RecordingError, match="calibration resolves to .*outside"):
        _open_everything(rec)
    assert trace.outside(rec, [top]) == []


def test_a_recording_with_its_paths_inside_still_opens(layout, monkeypatch):
    """The rule refuses nothing the spec allows: subfolders, ./ and a .. that stays inside."""
    rec, _, top = layout
    (rec / "ts").mkdir()
    (rec / "ts" / "t.csv").write_text("0\n0.014\n0.028\n")
    _rewrite(rec, left="./left/../left/%06d.png", timestamps="ts/t.csv")
    trace = OpenTrace(monkeypatch)
    with trace:
        _open_everything(rec)
    assert trace.outside(rec, [top]) == [] and any(p.endswith("t.csv") for p in trace.paths)


_SEGMENTS = st.sampled_from(["..", ".", "left", "right", "other", "%06d.png", "calibration.yaml", "~", "", "a", "rec"])
#: where a path may lead: into the recording (left/...), or to the files beside it and in /etc
_TARGETS = st.sampled_from([["left", "%06d.png"], ["right", "%06d.png"], ["calibration.yaml"], ["tsx.csv"],
                            ["other", "left", "%06d.png"], ["other", "calibration.yaml"], ["etc", "passwd"],
                            ["etc", "hostname"], []])


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(["left", "right", "timestamps", "calibration"]), start=st.sampled_from(["", "/", "top"]),
       up=st.integers(0, 9), target=_TARGETS, noise=st.lists(_SEGMENTS, max_size=3))
def test_any_path_in_recording_json_opens_nothing_outside(layout, monkeypatch, key, start, up, target, noise):
    """Hypothesis over recording.json's paths (relative, absolute, from the folder above, climbing
    any number of levels, to real files beside the recording and in /etc, with noise): whatever a
    path says, the recording opens or is refused with a RecordingError, and no file outside its
    folder is opened."""
    rec, _, top = layout
    head = {"": [], "/": [""], "top": [str(top)]}[start]
    path = "/".join(head + [".."] * up + noise + target) or "."
    original = (rec / "recording.json").read_text()
    try:
        _rewrite(rec, **{key: path})
        trace = OpenTrace(monkeypatch)
        with trace:
            try:
                _open_everything(rec)
            except RecordingError:
                pass
        assert trace.outside(rec, [top, "/etc"]) == [], path
    finally:
        (rec / "recording.json").write_text(original)
        monkeypatch.undo()
