"""A markerless run through the whole pipeline (app/pipeline/run.py with vision/texture.py): points of
interest first, predicted and never measured, scored against the simulator's truth; the surface found
from recording.json or from the images; a markerless run's tracks and their run."""

import json
import shutil

import numpy as np
import pytest

from app.pipeline import InputFacts, RunOptions, resolve_plan, run_plan, run_tracks
from app.pipeline.run import track_only
from vision.recording import Recording


def _run(rec, **opts):
    notes = []
    plan = resolve_plan(RunOptions(horizons_s=(0.1,), smooth=False, **opts), InputFacts.of(rec), log=notes.append)
    return run_plan(plan, rec, log=notes.append), notes


@pytest.fixture(scope="module")
def textured_run(textured_recording):
    rec = Recording(textured_recording)
    return rec, *_run(rec)


def test_points_of_interest_come_first_and_are_predicted_to_the_truth(textured_run, validate_format, tmp_path):
    rec, run, notes = textured_run
    res, truth = run.results, rec.truth
    P = truth.marker_xy_mm.shape[0]
    assert res.n_markers > P + 20
    assert not res.is_measurement[:P].any() and res.is_measurement[P:].all()
    assert np.array_equal(res.extra["is_point_of_interest"], np.arange(res.n_markers) < P)
    # in their given order, where they were named (the results' plane is the one the run found)
    assert np.abs(res.marker_xy_mm[:P] - rec.meta.points_xy_mm).max() < 0.3
    late = res.t >= 1.0
    u_true = res.frame.to_membrane(truth.position_mm)[1]
    one = np.abs(res.prior_mm[late, :P] - u_true[late])
    assert np.nanmean(one) < 0.15 and np.nanmax(one) < 1.0, (np.nanmean(one), np.nanmax(one))
    p3 = np.linalg.norm(res.position_prior_mm[late, :P] - truth.position_mm[late], axis=-1)
    assert np.nanmean(p3) < 0.15
    # what the tracker saw at the points of interest is kept, never used
    seen = np.isfinite(res.measured_mm[:, :P])
    visible = truth.visible_left & truth.visible_right
    assert seen.sum() > 0.3 * visible.sum() and not res.used[:, :P].any()
    wrong = np.abs(res.measured_mm[:, :P] - u_true) > 1.0
    assert wrong.sum() == 0
    from formats import save_results

    save_results(tmp_path / "r.npz", res)
    validate_format(tmp_path / "r.npz")


def test_the_surface_is_found_from_the_images_when_recording_json_is_silent(textured_recording, tmp_path):
    copy = tmp_path / "silent"
    shutil.copytree(textured_recording, copy)
    meta = json.loads((copy / "recording.json").read_text())
    del meta["membrane"]["surface"]
    (copy / "recording.json").write_text(json.dumps(meta))
    rec = Recording(copy)
    notes = []
    from app.pipeline.run import recording_calibration, recording_vision

    cal, _ = recording_calibration(rec, log=notes.append)
    vis = recording_vision(rec, cal, log=notes.append)
    assert vis.surface == "texture" and any("no markers found" in n for n in notes)
    with pytest.raises(ValueError, match="no markers were found"):
        recording_vision(rec, cal, surface="markers", log=notes.append)


def test_points_of_interest_given_replace_the_recordings(textured_recording):
    rec = Recording(textured_recording)
    pts = ((3.0, 4.0), (-12.5, 20.0))
    run, _ = _run(rec, points_xy=pts)
    res = run.results
    assert res.extra["is_point_of_interest"].sum() == 2
    assert np.abs(res.marker_xy_mm[:2] - np.array(pts)).max() < 0.3
    with pytest.raises(ValueError, match="beyond the membrane found"):
        _run(rec, points_xy=((3.0, 4.0), (70.0, 0.0)))


def test_a_markerless_tracks_file_runs_with_its_points_held_out(textured_recording):
    from app.pipeline.geometry import seen_markers

    rec = Recording(textured_recording)
    tracks = track_only(rec, log=lambda *a: None)
    P = rec.meta.points_xy_mm.shape[0]
    assert tracks.extra["is_point_of_interest"][:P].all() and not tracks.extra["is_point_of_interest"][P:].any()
    tracks = seen_markers(tracks, log=lambda *a: None)             # as `membrane run TRACKS` reads them
    poi = tracks.extra["is_point_of_interest"]
    P = int(poi.sum())
    out = run_tracks(tracks, resolve_plan(RunOptions(), InputFacts.of(tracks)).model, horizons_s=(0.1,),
                     smooth=False, log=lambda *a: None)
    assert not out.results.is_measurement[poi].any() and out.results.is_measurement[~poi].all()
    with pytest.raises(ValueError, match="points of interest"):
        run_tracks(tracks, out.config and resolve_plan(RunOptions(), InputFacts.of(tracks)).model,
                   measurement_markers=[0, P + 1], horizons_s=(0.1,), smooth=False, log=lambda *a: None)
