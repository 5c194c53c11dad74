"""The recording reader: the spec to the letter, and a clear error for each way to break it."""

import json
import shutil

import cv2
import numpy as np
import pytest

from formats import RecordingError
from formats.calibration import StereoCalibration, save_calibration
from vision.recording import Recording


def _calibration(size=(64, 48)):
    K = np.array([[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.0, -0.2, 0.01]))[0]
    return StereoCalibration(K, np.array([-0.1, 0.01, 0, 0, 0]), K, np.zeros(5), R, np.array([-80.0, 0.5, 2.0]), size)


def make_recording(root, n=4, size=(64, 48), **meta_changes):
    root.mkdir(parents=True, exist_ok=True)
    (root / "left").mkdir(exist_ok=True)
    (root / "right").mkdir(exist_ok=True)
    rng = np.random.default_rng(0)
    for k in range(n):
        for side in ("left", "right"):
            cv2.imwrite(str(root / side / f"{k:06d}.png"), rng.integers(0, 255, (size[1], size[0]), np.uint8))
    save_calibration(root / "calibration.yaml", _calibration(size))
    meta = {"format": "membrane-recording", "version": 1, "fps": 72, "frame_count": n, "left": "left/%06d.png",
            "right": "right/%06d.png", **meta_changes}
    meta = {k: v for k, v in meta.items() if v is not ...}
    (root / "recording.json").write_text(json.dumps(meta))
    return root


def test_opens_a_valid_recording(tmp_path, validate_format):
    rec = Recording(make_recording(tmp_path / "r"))
    validate_format(tmp_path / "r")
    assert rec.n_frames == 4 and rec.image_size == (64, 48)
    np.testing.assert_allclose(rec.t, np.arange(4) / 72)
    left, right = rec.frame(3)
    np.testing.assert_array_equal(left, cv2.imread(str(tmp_path / "r/left/000003.png"), cv2.IMREAD_UNCHANGED))
    assert right.shape == (48, 64)
    cal = rec.calibration
    ref = _calibration()
    np.testing.assert_allclose(cal.R, ref.R)
    np.testing.assert_allclose(cal.T, ref.T)
    # F from the calibration satisfies the epipolar constraint for a projected point pair
    X = np.array([[10.0, -5.0, 300.0]])
    ul, ur = cal.project(X, "left"), cal.project(X, "right")
    und = [cv2.undistortPoints(u.reshape(1, 1, 2), K, D, P=K).reshape(2) for u, K, D in
           ((ul, cal.K1, cal.D1), (ur, cal.K2, cal.D2))]
    assert abs(np.append(und[1], 1) @ cal.fundamental_matrix @ np.append(und[0], 1)) < 1e-6
    assert rec.truth is None


def test_opening_is_lazy(tmp_path, monkeypatch):
    root = make_recording(tmp_path / "r", n=30)
    calls = []
    import vision.recording as vr

    real, real_png = cv2.imread, vr.read_gray8
    monkeypatch.setattr(cv2, "imread", lambda *a, **k: calls.append(str(a[0])) or real(*a, **k))
    monkeypatch.setattr(vr, "read_gray8", lambda p: calls.append(str(p)) or real_png(p))
    rec = Recording(root)
    assert len(calls) == 2  # frame 0 of each camera, to check the sizes (grayscale PNG: the fast path alone)
    rec.frame(17)
    assert len(calls) == 4 and calls[-1].endswith("000017.png")


def test_frames_decode_as_opencv_decodes_them(tmp_path):
    """Grayscale PNG frames (the fast path) and BGR ones (OpenCV) read as cv2.imread reads them."""
    root = make_recording(tmp_path / "r", n=3)
    rng = np.random.default_rng(5)
    bgr = rng.integers(0, 255, (48, 64, 3), np.uint8)
    cv2.imwrite(str(root / "right/000001.png"), bgr)
    rec = Recording(root)
    for k in range(3):
        for side, img in zip(("left", "right"), rec.frame(k)):
            np.testing.assert_array_equal(img, cv2.imread(str(root / f"{side}/{k:06d}.png"), cv2.IMREAD_UNCHANGED))
    assert rec.frame(1)[1].shape == (48, 64, 3)


def test_timestamps_csv(tmp_path):
    root = make_recording(tmp_path / "r", timestamps="times.csv")
    (root / "times.csv").write_text("0.0\n0.013\n0.029\n0.041\n")
    np.testing.assert_allclose(Recording(root).t, [0.0, 0.013, 0.029, 0.041])


def test_video_source(tmp_path):
    root = make_recording(tmp_path / "r", n=5, left="left.avi", right="right.avi")
    for side in ("left", "right"):
        vw = cv2.VideoWriter(str(root / f"{side}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 72, (64, 48), False)
        assert vw.isOpened()
        for k in range(5):
            vw.write(np.full((48, 64), 40 * k, np.uint8))
        vw.release()
    rec = Recording(root)
    assert abs(float(rec.gray(3)[0].mean()) - 120) < 3
    assert abs(float(rec.gray(1)[1].mean()) - 40) < 3  # random access backwards


def _break(root, what):
    meta = json.loads((root / "recording.json").read_text())
    if what == "no json":
        (root / "recording.json").unlink()
    elif what == "bad json":
        (root / "recording.json").write_text("{not json")
    elif what in ("format", "version", "fps", "frame_count", "left"):
        meta.pop(what)
        (root / "recording.json").write_text(json.dumps(meta))
    elif what == "unknown format":
        meta["format"] = "other-recording"
        (root / "recording.json").write_text(json.dumps(meta))
    elif what == "unknown version":
        meta["version"] = 2
        (root / "recording.json").write_text(json.dumps(meta))
    elif what == "more frames":
        meta["frame_count"] = 3
        (root / "recording.json").write_text(json.dumps(meta))
    elif what == "fewer frames":
        (root / "right/000002.png").unlink()
    elif what == "size mismatch":
        cv2.imwrite(str(root / "right/000000.png"), np.zeros((40, 64), np.uint8))
    elif what == "no calibration node":
        (root / "calibration.yaml").write_text((root / "calibration.yaml").read_text().replace("K2:", "K9:"))
    elif what == "wrong shape":
        fs = cv2.FileStorage(str(root / "calibration.yaml"), cv2.FILE_STORAGE_WRITE)
        for k in ("image_width", "image_height"):
            fs.write(k, 64 if k == "image_width" else 48)
        for k in ("K1", "K2"):
            fs.write(k, np.eye(3))
        fs.write("D1", np.zeros((1, 5)))
        fs.write("D2", np.zeros((1, 5)))
        fs.write("R", np.eye(2))
        fs.write("T", np.zeros((3, 1)))
        fs.release()
    elif what == "no calibration":
        (root / "calibration.yaml").unlink()
    elif what == "timestamps back":
        meta["timestamps"] = "t.csv"
        (root / "t.csv").write_text("0\n0.1\n0.05\n0.2\n")
        (root / "recording.json").write_text(json.dumps(meta))
    elif what == "timestamps count":
        meta["timestamps"] = "t.csv"
        (root / "t.csv").write_text("0\n0.1\n")
        (root / "recording.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("what, match", [
    ("no json", r"recording.json: missing"), ("bad json", "not valid JSON"),
    ("format", "key 'format' missing"), ("version", "key 'version' missing"), ("fps", "key 'fps' missing"),
    ("frame_count", "key 'frame_count' missing"), ("left", "key 'left' missing"),
    ("unknown format", "unknown format 'other-recording'"), ("unknown version", "unknown version 2"),
    ("more frames", "has 4 frame files but frame_count is 3"), ("fewer frames", r"right frame file right/000002.png missing"),
    ("size mismatch", "left frames are 64x48 px but right frames are 64x40"),
    ("no calibration node", "node 'K2' missing"), ("wrong shape", r"'R' has shape \(2, 2\)"),
    ("no calibration", "neither calibration.yaml nor calibration/"),
    ("timestamps back", "not increasing at frame 2"), ("timestamps count", "2 timestamps but frame_count is 4"),
])
def test_broken_recordings_are_refused_clearly(tmp_path, what, match):
    root = make_recording(tmp_path / "r")
    _break(root, what)
    with pytest.raises(RecordingError, match=match):
        Recording(root)


def test_corrupt_frame_is_named_when_read(tmp_path):
    root = make_recording(tmp_path / "r")
    (root / "left/000002.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    rec = Recording(root)
    with pytest.raises(RecordingError, match=r"left/000002.png: unreadable or corrupt image"):
        rec.frame(2)
    rec.frame(1)  # the rest still reads


def test_truth_is_checked(tmp_path):
    root = make_recording(tmp_path / "r")
    np.savez(root / "truth.npz", t=np.arange(4.0))
    with pytest.raises(ValueError, match="truth.npz: required array 'radius_mm' missing"):
        Recording(root).truth
    shutil.rmtree(root)


def test_timestamps_with_two_columns_are_refused(tmp_path):
    root = make_recording(tmp_path / "r", timestamps="t.csv")
    (root / "t.csv").write_text("0,0\n1,0.1\n2,0.2\n3,0.3\n")
    with pytest.raises(RecordingError, match="one time per line, found 2 columns"):
        Recording(root)
