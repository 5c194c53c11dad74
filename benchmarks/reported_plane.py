"""The rim plane vision finds against the plane the results report, on recordings with truth.

    python benchmarks/reported_plane.py REC [REC ...]

For each recording (``membrane run``'s defaults: frame states on, the frequency tracked from the
recording's hint, no smoother): the offset along the true normal and the tilt of the rim plane as
vision found it (``run.tracks.frame``) and of the plane the results report (the rim moved by the
residual frame states, :func:`app.pipeline.reported_frame`); then the held-out markers' error one
frame ahead scored as an evaluator that shares no code with the project would score it: the
results' ``prior_mm`` against the truth's ``deflection_mm`` directly (no conversion of frames),
and the 3-D distance of ``position_prior_mm`` to the true positions. Scored after 1 s on
recordings shorter than 400 frames, else after 3 s.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from robustness import plane_errors  # noqa: E402

from app.pipeline import InputFacts, RunOptions, resolve_plan, run_recording  # noqa: E402
from vision.accuracy import match_markers_to_truth  # noqa: E402
from vision.recording import Recording  # noqa: E402


def direct_errors(res, truth, skip_s: float) -> tuple[float, float]:
    """Mean |prior - true deflection| and mean 3-D distance at the held-out markers, after ``skip_s``."""
    ids = match_markers_to_truth(res.frame, res.marker_xy_mm, truth)
    held = (~res.is_measurement) & (ids >= 0)
    if not held.any():
        return float("nan"), float("nan")
    rows = res.t >= res.t[0] + skip_s
    d = np.abs(res.prior_mm[rows][:, held] - truth.deflection_mm[rows][:, ids[held]])
    p = np.linalg.norm(res.position_prior_mm[rows][:, held] - truth.position_mm[rows][:, ids[held]], axis=-1)
    return float(np.nanmean(d)), float(np.nanmean(p))


def main(paths) -> None:
    print("| recording | rim offset (mm) | rim tilt (deg) | reported offset (mm) | reported tilt (deg) "
          "| held-out 1 frame, deflection (mm) | 3-D (mm) |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for p in paths:
        rec = Recording(p)
        quiet = lambda *a: None  # noqa: E731
        model = resolve_plan(RunOptions(), InputFacts.of_recording(rec), log=quiet).model     # the defaults
        run = run_recording(rec, model, horizons_s=(0.1,), smooth=False, log=quiet)
        rim, fr = run.tracks.frame, run.results.frame
        o0, t0 = plane_errors(rim.center_mm, rim.normal, rec.truth)
        o1, t1 = plane_errors(fr.center_mm, fr.normal, rec.truth)
        dd, d3 = direct_errors(run.results, rec.truth, 1.0 if rec.n_frames < 400 else 3.0)
        print(f"| {Path(p).name} | {o0:+.3f} | {t0:.3f} | {o1:+.3f} | {t1:.3f} | {dd:.3f} | {d3:.3f} |", flush=True)


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
