"""``membrane simulate``, ``calibrate`` and ``track``: making and reading recordings."""

from __future__ import annotations

import math
from pathlib import Path

from common.progress import Progress  # the commands' progress report (a tqdm bar, or a line every 10 s)

from .outputs import RECORDING_PARTS, check_inputs_exist, check_output, check_replaceable, folder_written_whole

#: The longest recording ``membrane simulate`` makes, s.
MAX_SIMULATE_S = 3600.0


def cmd_simulate(args) -> int:
    from simulator import simulate_recording

    if not (math.isfinite(args.seconds) and 0 < args.seconds <= MAX_SIMULATE_S):
        raise ValueError(f"--seconds {args.seconds:g}: a simulated recording lasts more than 0 and at most "
                         f"{MAX_SIMULATE_S:g} s (an hour of 72 fps stereo PNGs is about 13 GB and hours of rendering)")
    check_output(args.out, "--out", folder=True)
    check_replaceable(args.out, "--out", RECORDING_PARTS)
    if (Path(args.out) / "recording.json").exists():
        raise ValueError(f"--out {args.out}: a recording is already there (remove it or choose another --out)")
    # written whole: an interrupted simulation leaves the folder as it was (a half-made one is replaced)
    with folder_written_whole(args.out, "--out", ours=RECORDING_PARTS) as tmp:
        simulate_recording(tmp, preset_name=args.preset, seconds=args.seconds, seed=args.seed, workers=args.workers)
    print(f"wrote {args.out}")
    return 0


def cmd_calibrate(args) -> int:
    from formats.calibration import save_calibration
    from vision.calibrate import calibrate_stereo
    from vision.recording import Recording

    # the recording's own calibration file is not read: calibrate replaces it (even a broken one, with --force)
    rec = Recording(args.recording, read_calibration=False)
    out = Path(args.out) if args.out else rec.path / rec.meta.calibration
    check_output(out, "--out", inputs=[rec.path], allow=[rec.path / rec.meta.calibration])
    if out.exists() and not args.force:                    # refused before calibrating, not after
        raise ValueError(f"{out} exists; use --out FILE or --force to replace it")
    if rec.board is None:
        raise ValueError(f"{rec.path / 'recording.json'}: no 'board' (cols, rows, square_mm) to calibrate with")
    pairs = rec.calibration_pairs()
    if not pairs:
        raise ValueError(f"{rec.path}: no chessboard pairs in calibration/")
    b = rec.board
    cal, rep = calibrate_stereo(pairs, b["cols"], b["rows"], b["square_mm"], rec.image_size)
    print(f"{len(rep.pairs_used)} of {len(pairs)} pairs used" + (f" (board not found in {', '.join(rep.pairs_rejected)})"
                                                              if rep.pairs_rejected else ""))
    print(f"RMS reprojection error: left {rep.rms_left:.4f} px, right {rep.rms_right:.4f} px, "
          f"stereo {rep.rms_stereo:.4f} px")
    print(f"focal lengths: left {cal.K1[0, 0]:.2f} / {cal.K1[1, 1]:.2f} px, right {cal.K2[0, 0]:.2f} / "
          f"{cal.K2[1, 1]:.2f} px; baseline {cal.baseline_mm:.3f} mm")
    ref = None
    if (rec.path / rec.meta.calibration).is_file():
        try:
            from formats.calibration import load_calibration

            ref = load_calibration(rec.path / rec.meta.calibration)
        except ValueError as e:
            print(f"the recording's {rec.meta.calibration} is not readable ({e}); not compared")
    if ref is not None:
        rel = lambda a, b: 100 * (a / b - 1)  # noqa: E731
        print(f"against the recording's {rec.meta.calibration}: focal "
              f"{rel(cal.K1[0, 0], ref.K1[0, 0]):+.3f}% / {rel(cal.K1[1, 1], ref.K1[1, 1]):+.3f}% (left), "
              f"{rel(cal.K2[0, 0], ref.K2[0, 0]):+.3f}% / {rel(cal.K2[1, 1], ref.K2[1, 1]):+.3f}% (right), "
              f"baseline {rel(cal.baseline_mm, ref.baseline_mm):+.3f}%")
    save_calibration(out, cal, rms_px=rep.rms_stereo)
    print(f"wrote {out}")
    return 0


def cmd_track(args) -> int:
    check_inputs_exist(args.recording)
    from formats import save_tracks
    from vision.recording import Recording

    from ..pipeline import track_only

    check_output(args.out, "--out", inputs=[args.recording])
    rec = Recording(args.recording)
    tracks = track_only(rec, progress=Progress("track"), surface=args.surface, points_xy=args.points_xy)
    save_tracks(args.out, tracks)
    seen = tracks.available()
    print(f"{rec.n_frames} frames, {tracks.n_markers} markers, {seen.sum(axis=1).mean():.1f} measured per frame; "
          f"wrote {args.out}")
    return 0
