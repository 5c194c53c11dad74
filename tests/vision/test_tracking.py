"""Detection, stereo matching and tracking on a simulated recording, against its truth."""

import numpy as np

from formats import MembraneFrame
from vision.accuracy import match_markers_to_truth, tracking_accuracy
from vision.markers import MarkerParams, detect_markers
from vision.recording import Recording
from vision.stereo import match_stereo
from vision.tracking import initialise, track_recording


def _true_frame(truth):
    return MembraneFrame(truth.membrane_center_mm, truth.membrane_normal, truth.membrane_x_axis, truth.radius_mm)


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
    from dataclasses import replace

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
    # <= 0.5 % of the measurements of hidden markers (an earlier issue's target; the surround check
    # trades measured visible markers for it: without it, 99 % of them and 2-4 % hidden)
    assert acc["median_error_mm"] < 0.3
    assert acc["hidden_measured_fraction"] <= 0.005
    # the check protects the disc the centre is measured from (surround_support_px): the visible
    # markers it refuses beyond the marker's-edge rule (an instrument's edge beside them) were
    # measured several times worse than the rest. It costs measured visible markers (97 % was an
    # earlier issue's target, 99 % with the marker's-edge rule): at least 88 % here
    assert acc["detection_rate"] >= 0.88
    old = np.stack([f.position_mm for f in track_recording(rec, rec.calibration, frame, markers,
                                                            replace(params, surround_support_px=None))])
    def err(p):
        return np.linalg.norm(p - rec.truth.position_mm[:, ids], axis=2)

    measured, measured_old = np.isfinite(pos).all(axis=2), np.isfinite(old).all(axis=2)
    refused = measured_old & ~measured & vis[:, ids]
    kept = measured_old & measured & vis[:, ids]
    assert refused.sum() >= 20
    assert np.median(err(old)[refused]) > 2.5 * np.median(err(old)[kept])


def test_surround_level_rises_on_a_textured_membrane_and_stays_on_a_plain_one():
    """Wholly visible discs on a plain membrane keep the default level; on a strongly textured
    one (blotches of +-60 gray levels, as a real tissue's) the default would refuse many of them,
    and calibrate_surround raises the level until at most 10 % are refused."""
    import cv2

    from vision.markers import MarkerParams, detect_markers
    from vision.surround import cut_fraction, surround_arc
    from vision.tracking import TrackerParams, calibrate_surround

    rng = np.random.default_rng(0)
    h = w = 160
    centres = np.array([(x, y) for x in range(25, 150, 26) for y in range(25, 150, 26)], float)
    centres += rng.uniform(-0.5, 0.5, centres.shape)
    yy, xx = np.mgrid[0:h, 0:w]
    dark = np.zeros((h, w), bool)
    for cx, cy in centres:
        dark |= (xx - cx) ** 2 + (yy - cy) ** 2 <= 5.5**2
    params = TrackerParams(marker=MarkerParams(diameter_px=11.0))

    def image(texture):
        blotches = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 3.0)
        base = 180 + texture * blotches / blotches.std()
        img = np.where(dark, 15.0, base)
        return np.clip(cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7), 0, 255).astype(np.uint8)

    plain = [image(2.0) for _ in range(3)]
    assert calibrate_surround(plain, params) == 0.25
    textured = [image(60.0) for _ in range(3)]
    level = calibrate_surround(textured, params)
    assert level > 0.25
    # at the level found, at most 10 % of the (all visible) detections are refused; at the default, more
    R = 5.5
    cut = cut_fraction(R, R + params.surround_offset_px)

    def refused(lv):
        out = []
        for img in textured:
            d = detect_markers(img, params.marker)
            out.append(surround_arc(img, d.uv, R + params.surround_offset_px, d.contrast, level=lv) > cut)
        return float(np.concatenate(out).mean())

    assert refused(level) <= 0.1 < refused(0.25)
