"""The session's model changes (app/session/core.py): an invalid model refused and the last kept, the
latest change wins, a failing run reported, the measurement count, fits and undo."""

import threading

import numpy as np
import pytest

from app.session import Selection, Session
from estimator import ModelParams


def test_invalid_model_is_refused_and_the_last_kept(session):
    before = session.model
    with pytest.raises(ValueError, match="collocation points"):
        session.set_model(before.replace(M=3, N=5))       # 33 eigenfunctions, 24 points
    with pytest.raises(ValueError, match="method must be"):
        session.set_model(before.replace(method="magic"))
    with pytest.raises(ValueError, match="setpoint method supports one Fourier series"):
        session.set_model(before.replace(method="setpoint", frequency="track"))
    with pytest.raises(ValueError, match="mu must be"):
        session.set_model(before.replace(mu=-1.0))
    with pytest.raises(ValueError, match=f"only {session.n_markers} markers"):
        session.set_model(before, Selection(n_measurement=session.n_markers + 1))
    assert session.model == before


def test_latest_change_wins(session):
    done = []
    ev = threading.Event()

    def listener(gen, error):
        assert error is None
        done.append(gen)
        ev.set()

    session.listeners.append(listener)
    try:
        g1 = session.set_model(session.model.replace(M=2, N=2))
        g2 = session.set_model(session.model.with_method("setpoint").replace(M=1, N=1))
        for _ in range(100):
            if g2 in done:
                break
            ev.wait(0.2)
            ev.clear()
        assert g2 in done and g2 > g1
        assert session.model.M == 1 and session.model.method == "setpoint"
        assert session.current.config.n_ef == 3
    finally:
        session.listeners.remove(listener)
        session.set_model(ModelParams(), Selection(n_measurement=24), wait=True)


def test_a_failing_run_is_reported_and_the_model_kept(session):
    """Valid-looking values can break the numbers (rho = 1e-9: modes far too fast for the
    frame step): the background run fails, the listeners hear why, the last model stays."""
    before = session.model
    heard = []
    session.listeners.append(lambda gen, err: heard.append(err))
    try:
        session.set_model(before.replace(rho=1e-9), wait=True)
    finally:
        session.listeners.pop()
    assert heard and heard[-1] is not None and "cannot be discretised" in heard[-1]
    assert session.model == before and np.isfinite(session.current.run.prior_mm).all()


def test_default_measurement_count_and_too_many(short_recording):
    """The default is the paper's 30 (or all markers when fewer); asking for more than there are is an error."""
    s = Session(short_recording, log=lambda *a: None)
    n = min(30, s.n_markers)
    assert s.selection.n_measurement == n and s.current.is_measurement.sum() == n
    with pytest.raises(ValueError, match="500 measurement points asked for"):
        Session(short_recording, selection=Selection(n_measurement=500), log=lambda *a: None)


def test_fit_installs_the_fitted_model_and_undo_restores_the_previous(session):
    from estimator.fit.identify import log_likelihood

    session.set_model(ModelParams(), Selection(n_measurement=24), wait=True)
    before = session.model
    err0 = session.current.metrics.held_out.mean
    heard = []
    session.listeners.append(lambda gen, err: heard.append(err))
    try:
        session.fit(free=("sigma_w", "sigma_v_mm"), objective="innovations", max_evaluations=40, wait=True)
    finally:
        session.listeners.pop()
    assert heard == [None]
    res = session.last_fit
    before_err, after_err = session.fit_comparison
    assert before_err == pytest.approx(err0)
    if after_err > before_err:
        # a fit that predicts held-out markers worse than its start is shown, not applied ...
        assert session.model == before and session.pending_fit is not None and "not applied" in session.fit_status
        assert session.pending_fit.metrics.held_out.mean == pytest.approx(after_err)
        assert session.apply_pending_fit() and session.pending_fit is None     # ... unless the user applies it
        assert not session.apply_pending_fit()
    else:
        assert session.pending_fit is None and "fitted in" in session.fit_status
    assert session.current.metrics.held_out.mean == pytest.approx(after_err)
    assert session.model.sigma_v_mm == pytest.approx(res.values["sigma_v_mm"])
    assert session.model.sigma_w == pytest.approx(res.values["sigma_w"])
    assert session.model.frequency == before.frequency and session.previous_model == before
    # the fit is at least as likely as where it started (both computed afresh here)
    cfg = session.current.config
    start = cfg.replace(frequency="fixed", acquire_s=None, sigma_w=before.sigma_w, sigma_v_mm=before.sigma_v_mm,
                        omega=res.params.omega)
    ll_start, _ = log_likelihood(start, session.t, session.measured)
    ll_fit, _ = log_likelihood(cfg.replace(frequency="fixed", acquire_s=None), session.t, session.measured)
    assert ll_fit >= ll_start
    session.undo_fit()
    for _ in range(100):
        if session.model == before and not session.busy:
            break
        threading.Event().wait(0.05)
    assert session.model == before and session.previous_model is None
    assert session.undo_fit() is None


def test_a_model_change_during_a_fit_wins(session):
    session.set_model(ModelParams(), Selection(n_measurement=24), wait=True)
    session.last_fit = None
    session.fit(max_evaluations=400)
    wanted = session.model.replace(M=2, N=1)
    session.set_model(wanted, wait=True)
    for t in threading.enumerate():
        if t.name.startswith("membrane-fit"):
            t.join(timeout=60)
    assert session.model == wanted and session.last_fit is None


def test_with_too_few_markers_for_held_out_markers_the_fit_says_it_fitted_the_innovations(tmp_path):
    """The heart phantom (carried in tests/data): 4 points, 3 measured, M = N = 1 (N_EF = 3). Cross-
    validation over markers would leave 2 markers in for 3 modes: the innovations are fitted, the
    status says so, and the fit is applied only if it predicts the held-out point no worse."""
    from ...conftest import HEART_PHANTOM

    s = Session(HEART_PHANTOM, ModelParams(M=1, N=1, n_tp=2), Selection(n_measurement=3), log=lambda *a: None)
    assert s.current.config.n_ef == 3 and len(s.current.config.measurement) == 3
    before = s.current.metrics.held_out.mean
    s.fit(objective="held-out-markers", max_evaluations=20, wait=True)
    assert s.fit_status.startswith("held-out markers needs more than N_EF = 3 measurement markers (there are 3): "
                                   "the innovations were fitted instead")
    assert s.last_fit.objective == "innovations"
    assert s.fit_comparison[0] == pytest.approx(before)
    assert s.current.metrics.held_out.mean <= before


def test_a_markerless_session_predicts_its_points_of_interest_and_scores_them(textured_recording):
    """A textured recording in the app's session: the points of interest first, never measurement
    points (also after a model change), and the panel's held-out numbers are theirs, against the
    truth (the texture points have none)."""
    from vision.recording import Recording

    s = Session(textured_recording, log=lambda *a: None)
    P = Recording(textured_recording).meta.points_xy_mm.shape[0]
    assert s.poi[:P].all() and not s.poi[P:].any()
    cur = s.current
    assert not cur.is_measurement[:P].any() and cur.is_measurement[P:].all()
    m = cur.metrics
    assert m.reference == "truth"
    scored = int(np.isfinite(s.truth_deflection).all(axis=0).sum())
    assert scored == P and m.held_out.n % P == 0 and m.held_out.mean < 0.3
    s.set_model(s.model.replace(sigma_w=0.7), Selection(n_measurement=10, seed=2), wait=True)
    assert not s.current.is_measurement[:P].any() and s.current.is_measurement.sum() == 10
    codes = s.occlusion_states()
    assert codes.shape == (s.n_frames, s.n_markers) and (codes[:, :P] != 0).all()     # measured, never used
