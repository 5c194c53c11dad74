"""Vision benchmark: speed of the image stages and accuracy against the simulator's truth.

    python benchmarks/vision_speed.py [REC] [--frames 300]

REC defaults to a 20 s ``paper`` recording generated into a temporary folder (about 1 min).
Timings exclude image decoding (frames are decoded first) and run on one core (OpenCV and
BLAS pinned to one thread):

* full-image detection: Canny + fitEllipse in both images, stereo matching, triangulation
  and assignment to the marker map (what the tracker does for lost markers);
* steady-state tracking: search windows around predicted positions in both images, gating,
  epipolar check and triangulation, with predictions from the truth (+- 0.3 mm), as the
  estimator supplies them once it has converged;
* end to end: ``membrane run REC`` (decoding, tracking with the estimator, estimation).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

from formats import MembraneFrame
from vision.accuracy import match_markers_to_truth, tracking_accuracy
from vision.calibrate import calibrate_stereo
from vision.recording import Recording
from vision.rim import find_rim
from vision.tracking import StereoTracker, detect_and_triangulate, initialise


def _rigid_align(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation and translation with R A + t = B (Kabsch)."""
    ca, cb = A.mean(axis=0), B.mean(axis=0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    S = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ S @ U.T
    return R, cb - R @ ca


def main(rec_path: str | None, n_frames: int) -> None:
    cv2.setNumThreads(1)
    if rec_path is None:
        from simulator import simulate_recording

        tmp = Path(tempfile.mkdtemp()) / "paper20"
        print(f"generating a 20 s paper recording into {tmp} ...")
        simulate_recording(tmp, preset_name="paper", seconds=20.0, seed=0)
        rec_path = str(tmp)
    rec = Recording(rec_path)
    truth, cal_true = rec.truth, rec.calibration
    tf = MembraneFrame(truth.membrane_center_mm, truth.membrane_normal, truth.membrane_x_axis, truth.radius_mm)

    print("\n== calibration from the chessboard pairs ==")
    b = rec.board
    cal, rep = calibrate_stereo(rec.calibration_pairs(), b["cols"], b["rows"], b["square_mm"], rec.image_size)
    rel = lambda a, r: 100 * (a / r - 1)  # noqa: E731
    print(f"  RMS left {rep.rms_left:.4f} px, right {rep.rms_right:.4f} px, stereo {rep.rms_stereo:.4f} px")
    print(f"  focal error: left {rel(cal.K1[0, 0], cal_true.K1[0, 0]):+.3f}% / {rel(cal.K1[1, 1], cal_true.K1[1, 1]):+.3f}%, "
          f"right {rel(cal.K2[0, 0], cal_true.K2[0, 0]):+.3f}% / {rel(cal.K2[1, 1], cal_true.K2[1, 1]):+.3f}%  (target 0.5%)")
    print(f"  baseline error: {rel(cal.baseline_mm, cal_true.baseline_mm):+.3f}%  (target 0.5%)")

    print("\n== rim (true calibration / computed calibration) ==")
    ks = np.linspace(0, rec.n_frames - 1, 30).astype(int)
    grays = [rec.gray(int(k)) for k in ks]
    for name, c in (("true", cal_true), ("computed", cal)):
        # (the computed calibration's world frame is its own left camera, slightly rotated:
        # absolute positions differ by that rotation, see the aligned 3-D error below)
        frame, info = find_rim(c, [g[0] for g in grays], [g[1] for g in grays])
        ang = np.degrees(np.arccos(np.clip(frame.normal @ tf.normal, -1, 1)))
        print(f"  {name:8s}: centre {np.linalg.norm(frame.center_mm - tf.center_mm):.3f} mm, normal {ang:.3f} deg, "
              f"radius {frame.radius_mm - tf.radius_mm:+.3f} mm, RMS {info['rms_px']:.3f} px  (targets 0.5 mm, 0.5 deg, 0.5 mm)")

    frame, markers, params = initialise(rec, cal_true)
    ids = match_markers_to_truth(frame, markers.xy_mm, truth)
    F = min(n_frames, rec.n_frames)
    frames = [rec.gray(k) for k in range(F)]
    tracker = StereoTracker(cal_true, frame, markers, params)
    # predictions from the truth, as a converged estimator would give them
    _, u_true = frame.to_membrane(truth.position_mm[:F][:, ids])
    rng = np.random.default_rng(0)
    with threadpool_limits(1):
        t0 = time.perf_counter()
        for left, right in frames:
            detect_and_triangulate(cal_true, frame, left, right, params)
        full = (time.perf_counter() - t0) / F
        t0 = time.perf_counter()
        out = []
        for k, (left, right) in enumerate(frames):
            out.append(tracker.track(left, right, float(rec.t[k]), u_true[k] + rng.normal(0, 0.3, len(ids)),
                                     np.full(len(ids), 0.3)))
        steady = (time.perf_counter() - t0) / F
    src = np.stack([o.source for o in out])
    print(f"\n== speed per stereo frame (one core, decoding excluded, {F} frames, {len(markers)} markers) ==")
    print(f"  full-image detection + match + triangulate + assign: {full * 1e3:6.2f} ms = {1 / full:6.0f} frames/s  (target 300)")
    print(f"  steady-state tracking in search windows:             {steady * 1e3:6.2f} ms = {1 / steady:6.0f} frames/s  (target 1000)"
          f"  [{(src == 1).mean() * 100:.1f}% window, {(src == 2).mean() * 100:.2f}% full]")

    print("\n== end to end: membrane run (the estimator in the loop) ==")
    from app.pipeline import InputFacts, RunOptions, resolve_plan, run_recording

    t0 = time.perf_counter()
    paper = RunOptions(preset="paper", frequency="fixed", acquire_s="off", frame_states=False)   # the paper's system
    model = resolve_plan(paper, InputFacts.of_recording(rec), log=lambda *a: None).model
    run = run_recording(rec, model, log=lambda *a: None)
    el = time.perf_counter() - t0
    dur = rec.t[-1] - rec.t[0] + 1 / rec.fps
    print(f"  {rec.n_frames} frames ({dur:.1f} s) in {el:.2f} s = {dur / el:.1f}x real time  (target 10x)")
    acc = tracking_accuracy(run.results.frame, run.results.marker_xy_mm, run.tracks.position_mm, truth)
    print("\n== tracking accuracy (with the estimator in the loop, true calibration) ==")
    print(f"  markers: {acc['markers_tracked']} tracked of {acc['markers_true']}; {acc['measured_per_frame']:.1f} measured per frame")
    print(f"  detection: {100 * acc['detection_rate']:.2f}% of the markers truly visible in both cameras measured (target 99%)")
    print(f"  hidden markers measured: {acc['hidden_measured']} ({100 * acc['hidden_measured_fraction']:.2f}% of measurements; target 0)")
    print(f"  3-D error: median {acc['median_error_mm']:.3f} mm, 95% {acc['p95_error_mm']:.3f} mm (target median 0.3 mm)")
    print(f"  identity swaps: {acc['swaps']} in {acc['marker_frames']} marker-frames = {acc['swaps_per_1000']:.3f} per 1000 (target 0)")
    # with the computed calibration: rigid alignment of the triangulated centres to the truth
    try:
        from vision.tracking import track_recording

        frame_c, markers_c, params_c = initialise(rec, cal)
        ft = track_recording(rec, cal, frame_c, markers_c, params_c)
        pos = np.stack([f.position_mm for f in ft])
        ids_c = match_markers_to_truth(frame_c, markers_c.xy_mm, truth, tol_mm=5.0)
        ok = np.all(np.isfinite(pos), axis=2) & (ids_c >= 0)[None]
        A, B = pos[ok], truth.position_mm[:, np.maximum(ids_c, 0)][ok]
        R, t = _rigid_align(A, B)
        e = np.linalg.norm(A @ R.T + t - B, axis=1)
        print(f"  computed calibration, vision only, after a rigid alignment: 3-D median {np.median(e):.3f} mm, "
              f"95% {np.percentile(e, 95):.3f} mm")
    except ValueError as exc:  # reported, not hidden
        print(f"  computed calibration: {exc}")
    # ellipse-centre bias of a projected circle, closed form f r^2 sin(2 theta) / (4 Z^2)
    f = cal_true.K1[0, 0]
    theta = np.arccos(abs(tf.normal @ (tf.center_mm / np.linalg.norm(tf.center_mm))))
    bias = f * 2.5**2 * np.sin(2 * theta) / (4 * tf.center_mm[2] ** 2)
    print(f"\n  centre of a projected 5 mm circle vs projection of its centre: {bias:.4f} px at {np.degrees(theta):.1f} deg tilt "
          "(negligible; centroids are used as projected centres)")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("recording", nargs="?")
    p.add_argument("--frames", type=int, default=300)
    a = p.parse_args()
    main(a.recording, a.frames)
