"""The vision stage against OpenCV references and the simulator's ground truth."""

import cv2
import numpy as np

from vision.accuracy import match_markers_to_truth, tracking_accuracy
from vision.calibrate import board_points, calibrate_stereo, find_board
from vision.calibration import StereoCalibration
from vision.geometry import MembraneFrame
from vision.markers import MarkerParams, detect_markers, measure_in_windows
from vision.recording import Recording
from vision.rim import find_rim
from vision.stereo import match_stereo, sampson_distance, triangulate, undistort
from vision.tracking import initialise, track_recording


def _true_frame(truth):
    return MembraneFrame(truth.membrane_center_mm, truth.membrane_normal, truth.membrane_x_axis, truth.radius_mm)


# ----------------------------------------------------------------- synthetic references
def _cal():
    K = np.array([[650.0, 0, 160.2], [0, 652.0, 158.9], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.01, -0.27, 0.005]))[0]
    return StereoCalibration(K, np.array([-0.08, 0.05, 0.0005, -0.0003, 0.0]), K, np.array([-0.07, 0.04, 0, 0, 0.0]),
                             R, np.array([-78.0, 0.4, 20.0]), (320, 320))


def test_triangulation_recovers_exact_points():
    cal = _cal()
    X = np.random.default_rng(0).normal(size=(25, 3)) * [30, 30, 10] + [0, 0, 300]
    xl = undistort(cal.project(X, "left"), cal.K1, cal.D1)
    xr = undistort(cal.project(X, "right"), cal.K2, cal.D2)
    np.testing.assert_allclose(triangulate(cal, xl, xr), X, atol=1e-6)


def test_sampson_distance_against_epiline_distances():
    """Sampson's distance combines the two one-sided point-to-epipolar-line distances:
    1 / d_S^2 = 1 / d_right^2 + 1 / d_left^2 (both from cv2.computeCorrespondEpilines)."""
    cal = _cal()
    rng = np.random.default_rng(1)
    xl = rng.uniform(50, 270, (6, 2))
    xr = rng.uniform(50, 270, (5, 2))
    lines_r = cv2.computeCorrespondEpilines(xl.reshape(-1, 1, 2), 1, cal.F).reshape(-1, 3)
    lines_l = cv2.computeCorrespondEpilines(xr.reshape(-1, 1, 2), 2, cal.F).reshape(-1, 3)
    d_right = np.abs(lines_r @ np.column_stack([xr, np.ones(5)]).T)        # (6, 5)
    d_left = np.abs(lines_l @ np.column_stack([xl, np.ones(6)]).T).T       # (6, 5)
    np.testing.assert_allclose(sampson_distance(cal.F, xl, xr), 1 / np.sqrt(1 / d_right**2 + 1 / d_left**2), rtol=1e-9)


def _disc_image(centres, radius, size=(120, 120), ss=8, occluder=None):
    """Dark discs on a bright background, area-sampled (independent of the simulator)."""
    h, w = size
    ys, xs = np.mgrid[0:h * ss, 0:w * ss]
    u, v = (xs + 0.5) / ss - 0.5, (ys + 0.5) / ss - 0.5
    img = np.full(u.shape, 200.0)
    for cx, cy in centres:
        img[(u - cx) ** 2 + (v - cy) ** 2 <= radius**2] = 20.0
    if occluder is not None:
        img[u > occluder] = 110.0
    img = cv2.resize(img.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def test_detectors_find_disc_centres():
    centres = np.array([[30.3, 40.7], [80.55, 35.2], [60.1, 90.9]])
    img = _disc_image(centres, 5.5)
    d = detect_markers(img, MarkerParams(diameter_px=11.0))
    assert len(d) == 3
    got = d.uv[np.argsort(np.linalg.norm(d.uv[:, None] - centres[None], axis=2).argmin(axis=1))]
    np.testing.assert_allclose(np.sort(d.uv, axis=0), np.sort(centres, axis=0), atol=0.05)
    uv, ok = measure_in_windows(img, centres + [0.8, -0.6], 10, MarkerParams(diameter_px=11.0),
                                expected_diameter=np.full(3, 11.0), expected_ratio=np.ones(3))
    assert ok.all() and got.shape == (3, 2)
    np.testing.assert_allclose(uv, centres, atol=0.05)


def test_window_rejects_a_half_hidden_marker():
    img = _disc_image([[50.0, 50.0]], 5.5, occluder=51.5)  # an instrument over the right part
    uv, ok = measure_in_windows(img, np.array([[50.0, 50.0]]), 10, MarkerParams(diameter_px=11.0),
                                expected_diameter=np.array([11.0]), expected_ratio=np.array([1.0]))
    assert not ok[0]


# -------------------------------------------------------------- on a simulated recording
def test_calibration_from_chessboards(short_recording):
    rec = Recording(short_recording)
    b = rec.board
    cal, rep = calibrate_stereo(rec.calibration_pairs(), b["cols"], b["rows"], b["square_mm"], rec.image_size)
    ref = rec.calibration
    assert rep.rms_stereo < 0.2 and not rep.pairs_rejected
    for got, true in ((cal.K1[0, 0], ref.K1[0, 0]), (cal.K1[1, 1], ref.K1[1, 1]),
                      (cal.K2[0, 0], ref.K2[0, 0]), (cal.K2[1, 1], ref.K2[1, 1])):
        assert abs(got / true - 1) < 0.005
    assert abs(cal.baseline_mm / ref.baseline_mm - 1) < 0.005
    # found corners against cv2.projectPoints of the true board poses
    poses = np.load(short_recording / "calibration" / "board_poses.npz")
    obj = board_points(b["cols"], b["rows"], b["square_mm"]).astype(np.float64)
    left, _ = rec.calibration_pairs()[0]
    corners = find_board(cv2.imread(str(left), cv2.IMREAD_GRAYSCALE), b["cols"], b["rows"])
    true = ref.project(obj @ poses["R"][0].T + poses["t"][0], "left")
    assert np.median(np.linalg.norm(corners - true, axis=1)) < 0.1


def test_rim_and_membrane_frame(short_recording):
    rec = Recording(short_recording)
    ks = np.linspace(0, rec.n_frames - 1, 20).astype(int)
    frame, info = find_rim(rec.calibration, [rec.gray(k)[0] for k in ks], [rec.gray(k)[1] for k in ks])
    tf = _true_frame(rec.truth)
    assert np.linalg.norm(frame.center_mm - tf.center_mm) < 0.5
    assert np.degrees(np.arccos(np.clip(frame.normal @ tf.normal, -1, 1))) < 0.5
    assert abs(frame.radius_mm - tf.radius_mm) < 0.5
    np.testing.assert_allclose(frame.x_axis, tf.x_axis, atol=0.01)
    assert info["rms_px"] < 0.5


def test_detection_and_stereo_against_truth(short_recording):
    rec = Recording(short_recording)
    tr, cal = rec.truth, rec.calibration
    tf = _true_frame(tr)
    found = total = 0
    errs, err3 = [], []
    for k in range(0, rec.n_frames, 9):
        left, right = rec.gray(k)
        dets = []
        for side, img, vis in (("left", left, tr.visible_left[k]), ("right", right, tr.visible_right[k])):
            d = detect_markers(img, MarkerParams(diameter_px=10.9))
            dets.append(d)
            uv = cal.project(tr.position_mm[k], side)
            dist = np.linalg.norm(d.uv[:, None] - uv[None], axis=2)
            for m in np.flatnonzero(vis):
                total += 1
                if dist[:, m].min() < 2:
                    found += 1
                    errs.append(dist[:, m].min())
        pairs, X, _ = match_stereo(cal, dets[0].uv, dets[1].uv, frame=tf)
        dist3 = np.linalg.norm(X[:, None] - tr.position_mm[k][None], axis=2)
        err3.extend(dist3.min(axis=1))
        assert np.all(dist3.min(axis=1) < 2.0)  # every stereo pair is a real marker
    assert found / total >= 0.99
    assert np.median(errs) < 0.06
    assert np.median(err3) < 0.3


def test_vision_only_tracking(short_recording):
    rec = Recording(short_recording)
    frame, markers, params = initialise(rec, rec.calibration)
    ft = track_recording(rec, rec.calibration, frame, markers, params)
    pos = np.stack([f.position_mm for f in ft])
    acc = tracking_accuracy(frame, markers.xy_mm, pos, rec.truth)
    ids = match_markers_to_truth(frame, markers.xy_mm, rec.truth)
    assert np.all(ids >= 0) and np.unique(ids).size == ids.size
    # every marker visible in both cameras in at least 20 % of the frames is in the map
    vis = rec.truth.visible_left & rec.truth.visible_right
    assert set(np.flatnonzero(vis.mean(axis=0) >= 0.2)) <= set(ids)
    assert acc["swaps"] == 0
    assert acc["detection_rate"] >= 0.98
    assert acc["median_error_mm"] < 0.3
    assert acc["hidden_measured_fraction"] < 0.05
