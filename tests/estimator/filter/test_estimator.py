"""The estimator against filterpy, an analytic membrane, and bad input."""

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.stats import multivariate_normal

from estimator import MembraneEstimator, choose_measurement_markers, preset


def _markers(n, a=60.0, seed=0):
    rng = np.random.default_rng(seed)
    return a * np.sqrt(rng.uniform(0.01, 0.85, n)), rng.uniform(-np.pi, np.pi, n)


def _paper(n=40, n_meas=30, **kw):
    r, phi = _markers(n)
    return preset("paper", marker_r_mm=r, marker_phi=phi, measurement=choose_measurement_markers(n, n_meas, 0), **kw)


def _masked_run(rng, cfg, k):
    """Frame k of a masked test signal: time step, measurements, mask (with a stretch of no data)."""
    dt = rng.choice([1 / 72, 1 / 72, 2 / 72, 0.031]) if k else 0.0
    mask = rng.uniform(size=cfg.n_cp) < 0.5
    if 40 <= k < 55:
        mask[:] = False
    return dt, mask


def test_filter_matches_filterpy_step_by_step():
    """The augmented filter: same masked data, frames with no measurement, irregular steps: 1e-9."""
    cfg = _paper(sigma_w=3.0, sigma_theta=2.0)
    est = MembraneEstimator(cfg)
    nf = est.P.shape[0]
    kf = KalmanFilter(dim_x=nf, dim_z=cfg.n_cp)
    kf.x, kf.P = est.x[:nf].reshape(-1, 1).copy(), est.P.copy()
    rng = np.random.default_rng(7)
    t = 0.0
    H_full = np.hstack([est.H, np.zeros((est.H.shape[0], nf - est.n_ef))])
    r_meas = np.asarray(cfg.marker_r_mm)[list(cfg.measurement)]
    for k in range(120):
        dt, mask = _masked_run(rng, cfg, k)
        t += dt
        u = 5 * np.sin(4.1 * t) * (1 - (r_meas / 60) ** 2) + rng.normal(0, 0.3, cfg.n_cp)
        if k:
            Phi, Q = est.dynamics.discretize(t - est.t)
            kf.predict(F=Phi, Q=Q)
        prior_mean = est.estimate(t)
        report = est.update(u, mask, t)
        if mask.any():
            kf.update(u[mask].reshape(-1, 1), R=cfg.sigma_v_mm**2 * np.eye(mask.sum()), H=H_full[mask])
            assert report.log_likelihood == pytest.approx(
                multivariate_normal(np.zeros(mask.sum()), kf.S).logpdf(kf.y.ravel()), rel=1e-9
            )
        np.testing.assert_allclose(est.x, kf.x.ravel(), rtol=1e-9, atol=1e-9 * np.abs(kf.x).max())
        np.testing.assert_allclose(est.P, kf.P, rtol=1e-9, atol=1e-9 * np.abs(kf.P).max())
        np.testing.assert_allclose(prior_mean, est.H_markers @ kf.x_prior.ravel()[: est.n_ef] if k else prior_mean,
                                   rtol=1e-9, atol=1e-9)
        assert report.n_used == mask.sum()


def test_step_is_estimate_then_update_and_matches_filterpy():
    """``step`` (one compiled call a frame) against filterpy's KalmanFilter on the same masked
    data with NaNs, frames with no measurement and irregular steps: prior at the markers,
    posterior, log-likelihood and the report, to 1e-9."""
    cfg = _paper(sigma_w=3.0, sigma_theta=2.0)
    est = MembraneEstimator(cfg)
    nf = est.P.shape[0]
    kf = KalmanFilter(dim_x=nf, dim_z=cfg.n_cp)
    kf.x, kf.P = est.x[:nf].reshape(-1, 1).copy(), est.P.copy()
    H_full = np.hstack([est.H, np.zeros((est.H.shape[0], nf - est.n_ef))])
    r_meas = np.asarray(cfg.marker_r_mm)[list(cfg.measurement)]
    rng = np.random.default_rng(11)
    t, n_nan = 0.0, 0
    for k in range(150):
        dt, mask = _masked_run(rng, cfg, k)
        t += dt
        u = 5 * np.sin(4.1 * t) * (1 - (r_meas / 60) ** 2) + rng.normal(0, 0.3, cfg.n_cp)
        u[rng.uniform(size=cfg.n_cp) < 0.1] = np.nan
        if k:
            Phi, Q = est.dynamics.discretize(t - est.t)
            kf.predict(F=Phi, Q=Q)
        prior, report = est.step(u, mask, t)
        use = mask & ~np.isnan(u)
        n_nan += int((mask & np.isnan(u)).sum())
        np.testing.assert_allclose(prior, est.H_markers @ kf.x.ravel()[: est.n_ef], rtol=1e-9, atol=1e-9)
        if use.any():
            kf.update(u[use].reshape(-1, 1), R=cfg.sigma_v_mm**2 * np.eye(use.sum()), H=H_full[use])
            assert report.log_likelihood == pytest.approx(
                multivariate_normal(np.zeros(use.sum()), kf.S).logpdf(kf.y.ravel()), rel=1e-9)
        np.testing.assert_allclose(est.x, kf.x.ravel(), rtol=1e-9, atol=1e-9 * np.abs(kf.x).max())
        np.testing.assert_allclose(est.P, kf.P, rtol=1e-9, atol=1e-9 * np.abs(kf.P).max())
        assert np.array_equal(report.used, use) and report.t == t
    assert est.n_nan == n_nan and est.n_updates == 150


@pytest.mark.parametrize("overrides", [
    {"gate_probability": 0.999, "frame_states": True},
    {"frequency": "track", "acquire_s": 2.0},
    {"frequency": "track", "n_tr": 1, "omega_resp": 1.5},
])
def test_step_equals_estimate_and_update_on_the_numpy_path(overrides):
    """``step`` on the compiled path against ``estimate`` + ``update`` on the numpy path (an
    independent implementation, tested against filterpy above), with the gate and frame states,
    tracked and acquired fundamentals (each with its run's acquisition), respiration, an outlier and
    a long pause: 1e-9."""
    from estimator import Acquisition

    cfg = _paper(**overrides)
    fast, ref = MembraneEstimator(cfg), MembraneEstimator(cfg, backend="numpy")
    fast_acq, ref_acq = Acquisition(cfg), Acquisition(cfg)
    r_meas = np.asarray(cfg.marker_r_mm)[list(cfg.measurement)]
    rng = np.random.default_rng(3)
    times = np.concatenate([np.arange(0, 4, 1 / 72), 6.0 + np.arange(0, 1, 1 / 72)])  # a 2 s pause
    for k, t in enumerate(times):
        u = (5 * np.sin(2 * np.pi * 1.1 * t) * (1 - (r_meas / 60) ** 2) + np.sin(1.5 * t)
             + rng.normal(0, 0.3, cfg.n_cp))
        if k == 150:
            u[4] += 30.0                                   # a wrong association
        mask = rng.uniform(size=cfg.n_cp) < 0.6
        prior, report = fast.step(u, mask, t)
        expect = ref.estimate(t)
        expect_report = ref.update(u, mask, t)
        fast_acq.offer(fast, t, np.where(report.used, u, np.nan), np.where(mask, u, np.nan))
        ref_acq.offer(ref, t, np.where(expect_report.used, u, np.nan), np.where(mask, u, np.nan))
        np.testing.assert_allclose(prior, expect, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(fast.x, ref.x, rtol=1e-9, atol=1e-9 * max(np.abs(ref.x).max(), 1.0))
        np.testing.assert_allclose(fast.P, ref.P, rtol=1e-9, atol=1e-9 * np.abs(ref.P).max())
        assert np.array_equal(report.used, expect_report.used)
        assert np.array_equal(report.rejected, expect_report.rejected)
        assert report.log_likelihood == pytest.approx(expect_report.log_likelihood, rel=1e-9, abs=1e-9)
    np.testing.assert_allclose(fast.omega_ref, ref.omega_ref, rtol=1e-12)
    assert fast.gaps == ref.gaps and len(fast_acq.acquisitions) == len(ref_acq.acquisitions)
    if cfg.acquire_s is not None:
        assert fast_acq.acquisitions


def test_a_compiled_steps_report_is_the_frozen_dataclass_its_constructor_makes():
    """``_step_report`` (the compiled step's fast constructor) against the dataclass's own
    ``__init__``: equal fields (``dataclasses.fields``), and frozen alike."""
    import dataclasses

    from estimator.filter.estimator import StepReport, _step_report

    args = (1.5, np.array([True, False]), np.array([False, True]), 3, -2.25, 0.75)
    fast, ref = _step_report(*args), StepReport(*args)
    assert type(fast) is StepReport
    for f in dataclasses.fields(StepReport):
        assert getattr(fast, f.name) is getattr(ref, f.name)
    assert fast.n_used == 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.t = 2.0


def test_step_rejects_bad_input_and_keeps_the_state():
    est, ref = MembraneEstimator(_paper()), MembraneEstimator(_paper(), backend="numpy")
    rng = np.random.default_rng(0)
    for k in range(5):
        u = rng.normal(0, 1, 30)
        est.step(u, None, k / 72)
        ref.update(u, None, k / 72)
    x, P = est.x.copy(), est.P.copy()
    u = np.zeros(30)
    u[3] = np.inf
    with pytest.raises(ValueError, match="infinite"):
        est.step(u, None, 5 / 72)
    with pytest.raises(ValueError, match=r"u must have shape \(30,\)"):
        est.step(np.zeros(29), None, 5 / 72)
    with pytest.raises(ValueError, match=r"mask must have shape \(30,\)"):
        est.step(np.zeros(30), np.ones(3, bool), 5 / 72)
    with pytest.raises(ValueError, match="must not go backwards"):
        est.step(np.zeros(30), None, 1 / 72)
    with pytest.raises(ValueError, match="finite"):
        est.step(np.zeros(30), None, np.nan)
    assert np.array_equal(est.x, x) and np.array_equal(est.P, P) and est.n_updates == 5
    # the frame after the refused ones starts from the state they left alone
    np.testing.assert_allclose(est.estimate(5 / 72), ref.estimate(5 / 72), rtol=1e-9, atol=1e-12)
    prior, _ = est.step(np.ones(30), None, 5 / 72)
    np.testing.assert_allclose(prior, ref.estimate(5 / 72), rtol=1e-9, atol=1e-12)
    ref.update(np.ones(30), None, 5 / 72)
    np.testing.assert_allclose(est.x, ref.x, rtol=1e-9, atol=1e-12)


def _analytic_membrane(cfg, theta, t, r, phi, est):
    """Steady state of one eigenmode driven by p(t) = sum theta Fourier terms (closed form)."""
    k = est.basis.k[0]
    shape = est.basis.values(r, phi)[:, 0]
    c, a, b = theta[0], theta[1::2], theta[2::2]
    alpha = np.full_like(t, c / (cfg.mu * k**2))
    for j, (aj, bj) in enumerate(zip(a, b), start=1):
        w = j * cfg.omega
        H = 1.0 / (cfg.mu * k**2 - cfg.rho * w**2 + 1j * cfg.d * w)
        alpha += np.real((aj - 1j * bj) * H * np.exp(1j * w * t))
    return alpha[:, None] * shape[None, :]


@pytest.mark.parametrize("method, sigma_w, mean_tol, max_tol", [("augmented", 0.05, 0.08, 0.5), ("setpoint", 2.0, 0.7, 6.0)])
def test_reconstructs_an_analytic_single_mode_membrane(method, sigma_w, mean_tol, max_tol):
    """Truth from the closed-form forced response of the fundamental mode (independent of the
    filter's discretisation); about half of the markers missing each frame and 0.4 s with none.

    The tolerances differ because the methods do: the setpoint fit differentiates the
    posterior velocity at 72 fps, and its Fourier fit is pulled towards the truth only by
    the share of each correction that the filter puts into the acceleration. It needs a
    larger sigma_w and stays about ten times less accurate (benchmarks/estimator_speed.py).
    """
    r, phi = _markers(40, seed=2)
    meas = choose_measurement_markers(40, 30, seed=1)
    held = np.setdiff1d(np.arange(40), meas)
    cfg = preset("paper", marker_r_mm=r, marker_phi=phi, measurement=meas, excitation="modes", n_te=1,
                 n_tp=3, method=method, sigma_w=sigma_w, sigma_theta=0.05, sigma_v_mm=0.2)
    est = MembraneEstimator(cfg)
    theta = np.array([4.0, 10.0, -3.0, 4.0, 2.0, -1.5, 1.0])  # c, a1, b1, a2, b2, a3, b3
    t = np.arange(0, 16, 1 / 72)
    truth = _analytic_membrane(cfg, theta, t, r, phi, est)
    rng = np.random.default_rng(0)
    prior = np.empty_like(truth)
    gap = (t > 12.0) & (t < 12.4)
    for k in range(t.size):
        prior[k] = est.estimate(t[k])
        mask = (rng.uniform(size=30) < 0.5) & ~gap[k]
        est.update(truth[k, meas] + rng.normal(0, 0.2, 30), mask, t[k])
    late = t > 8
    err = np.abs(prior[late][:, held] - truth[late][:, held])
    assert np.abs(truth).max() > 20
    assert err.mean() < mean_tol
    assert err.max() < max_tol  # includes the 0.4 s without data
    mean, std = est.deflection(r[held], phi[held])
    np.testing.assert_allclose(mean, truth[-1, held], atol=3 * mean_tol)
    assert np.all(std > 0)
    if method == "augmented":  # exact model: the Fourier coefficients themselves are recovered
        np.testing.assert_allclose(est.fourier_coefficients()[0], theta, atol=0.1)
        assert np.all(std < 0.2)


def test_chi_square_gate_rejects_and_reports_an_outlier():
    cfg = _paper(gate_probability=0.999)
    est = MembraneEstimator(cfg)
    rng = np.random.default_rng(0)
    for k in range(100):
        est.update(rng.normal(0, 0.3, 30), None, k / 72)
    u = rng.normal(0, 0.3, 30)
    u[4] = 25.0  # a wrong association
    report = est.update(u, None, 100 / 72)
    assert report.rejected[4] and report.rejected.sum() == 1
    assert not report.used[4] and report.n_used == 29
    ungated = MembraneEstimator(cfg.replace(gate_probability=None))
    assert ungated.update(u, None, 0.0).rejected.sum() == 0


def test_nan_counts_as_missing():
    est = MembraneEstimator(_paper())
    u = np.zeros(30)
    u[[2, 5]] = np.nan
    mask = np.ones(30, bool)
    mask[5] = False
    report = est.update(u, mask, 0.0)
    assert report.n_nan == 1 and report.n_used == 28 and not report.used[2]
    report = est.update(np.full(30, np.nan), None, 0.1)
    assert report.n_used == 0 and report.log_likelihood == 0.0 and est.n_nan == 31


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_an_offered_infinite_measurement_is_refused_and_a_masked_one_ignored(backend):
    est = MembraneEstimator(_paper(), backend=backend)
    u, mask = np.zeros(30), np.ones(30, bool)
    u[7] = np.inf
    with pytest.raises(ValueError, match="infinite"):
        est.update(u, mask, 0.0)
    assert est.t is None and est.n_updates == 0
    mask[7] = False
    u[9] = np.nan
    report = est.update(u, mask, 0.0)
    assert report.n_used == 28 and report.n_nan == 1 and not report.used[7] and not report.used[9]


def test_bad_shapes_and_times():
    est = MembraneEstimator(_paper())
    with pytest.raises(ValueError, match=r"u must have shape \(30,\)"):
        est.update(np.zeros(29), None, 0.0)
    with pytest.raises(ValueError, match=r"mask must have shape \(30,\)"):
        est.update(np.zeros(30), np.ones(3, bool), 0.0)
    est.update(np.zeros(30), None, 1.0)
    with pytest.raises(ValueError, match="must not go backwards"):
        est.update(np.zeros(30), None, 0.5)
    with pytest.raises(ValueError, match="must not go backwards"):
        est.estimate(0.9)


# --------------------------------------------------------------------------- robustness
def _fem_markers(seconds=12.0, seed=0):
    """The simulator's finite-element membrane (an independent truth) at 40 markers: the scene,
    times, true world positions (F, 40, 3) and deflections (F, 40)."""
    from simulator.simulate import build_scene, run_physics

    scene = build_scene("paper", seed=seed, fem_h_mm=3.0, spin_up_s=3.0)
    t = np.arange(int(seconds * scene.preset.fps)) / scene.preset.fps
    fields, _ = run_physics(scene, t, progress=False)
    u = fields @ scene.mesh.interpolation(scene.marker_xy).T.toarray()
    pos = scene.frame.to_world(np.broadcast_to(scene.marker_xy, u.shape + (2,)), u)
    return scene, t, pos, u


def _held_out_error(scene, t, frame, measured, truth_u, model, meas):
    from app.pipeline import make_config
    from estimator import run_filter

    xy = frame.to_membrane(scene.frame.to_world(scene.marker_xy, 0.0))[0]
    run = run_filter(make_config(xy, frame, meas, model), t, measured, horizons_s=(1 / 72,))
    held = np.setdiff1d(np.arange(measured.shape[1]), meas)
    late = t >= 4.0
    return float(np.mean(np.abs(run.ahead_mm[0][late][:, held] - truth_u[late][:, held]))), run


def test_frame_states_absorb_a_rim_plane_found_off_by_half_a_mm_and_half_a_degree():
    """Tracks of the FEM membrane measured in a frame 0.5 mm behind the true rim plane and tilted
    by 0.5 degrees: with the residual frame states the held-out markers are predicted as well as
    in the true frame; without them the bias stays in every prediction (partly absorbed by the
    modes' mean: 1.75x the error with the states at the default N = 1, over 1.8x at N = 2)."""
    from scipy.spatial.transform import Rotation

    from estimator import ModelParams, select_measurement
    from formats import MembraneFrame

    scene, t, pos, _ = _fem_markers()
    fr = scene.frame
    rng = np.random.default_rng(1)
    noisy = pos + rng.normal(0, 0.05, pos.shape)
    missing = rng.uniform(size=pos.shape[:2]) < 0.5
    meas = select_measurement(40, n_measurement=30, seed=0)
    normal = Rotation.from_rotvec(np.deg2rad(0.5) * fr.x_axis).apply(fr.normal)
    off = MembraneFrame.from_plane(fr.center_mm - 0.5 * fr.normal, normal, fr.radius_mm)
    model = ModelParams(omega=2 * np.pi * scene.preset.heart_hz, frequency="fixed", sigma_v_mm=0.05)
    errors = {}
    for name, frame in (("true", fr), ("off", off)):
        u = frame.to_membrane(noisy)[1]
        u[missing] = np.nan
        truth_u = frame.to_membrane(pos)[1]           # what the markers' true positions are in that frame
        for states in (False, True):
            errors[name, states], run = _held_out_error(scene, t, frame, u, truth_u,
                                                        model.replace(frame_states=states), meas)
            if name == "off" and states:
                o, tx, ty = run.states[-1, -3:]
                # the frame states found the offset (0.5 mm at the centre) and the tilt (tan 0.5 deg at the rim)
                assert o == pytest.approx(0.5, abs=0.05)
                assert np.hypot(tx, ty) == pytest.approx(60 * np.tan(np.deg2rad(0.5)), abs=0.1)
    assert errors["off", True] <= errors["true", False] * 1.02
    assert errors["off", True] == pytest.approx(errors["true", True], rel=0.02)
    assert errors["off", False] > 1.5 * errors["off", True]


def test_the_default_gate_rejects_a_misidentified_marker_and_a_burst_of_outliers_without_dragging():
    """On the FEM membrane: a 12 mm misidentification is rejected; a burst of 10 frames in which a
    third of the measured markers are 4-12 mm off is rejected whole, and the prediction at the
    held-out markers after it is as good as without the burst. On clean data the default gate
    rejects almost nothing (< 0.1 %)."""
    from estimator import ModelParams, select_measurement

    scene, t, pos, u_true = _fem_markers()
    rng = np.random.default_rng(2)
    u = u_true + rng.normal(0, 0.05, u_true.shape)
    u[rng.uniform(size=u.shape) < 0.5] = np.nan
    meas = select_measurement(40, n_measurement=30, seed=0)
    model = ModelParams(omega=2 * np.pi * scene.preset.heart_hz, frequency="fixed", sigma_v_mm=0.05)
    assert model.gate_probability == 0.9999                 # on by default
    clean_err, clean = _held_out_error(scene, t, scene.frame, u, u_true, model, meas)
    offered = np.isfinite(u[:, meas])
    assert clean.rejected[:, meas].sum() / offered.sum() < 1e-3
    bad = u.copy()
    k_mis = 500
    m_mis = meas[np.flatnonzero(np.isfinite(u[k_mis, meas]))[0]]
    bad[k_mis, m_mis] += 12.0
    burst = slice(600, 610)
    hit = np.zeros_like(bad, bool)
    hit[burst, meas[::3]] = True
    hit &= np.isfinite(u)                                   # a third of the markers measured then
    bad[hit] = u_true[hit] + rng.choice([-1, 1], hit.sum()) * rng.uniform(4, 12, hit.sum())
    err, run = _held_out_error(scene, t, scene.frame, bad, u_true, model, meas)
    assert run.rejected[k_mis, m_mis]
    assert run.rejected[hit].all()
    assert err == pytest.approx(clean_err, rel=0.01)
    ungated, _ = _held_out_error(scene, t, scene.frame, bad, u_true, model.replace(gate_probability=None), meas)
    assert ungated > 1.05 * clean_err                       # without the gate the burst drags the state


def test_the_gate_does_not_lock_the_filter_out_when_most_measurements_disagree():
    """A few measurements far from the prediction are rejected; when most of a frame's are, the
    prediction is what is wrong (a step the model did not foresee) and the frame is used whole."""
    est = MembraneEstimator(_paper(gate_probability=0.9999))
    rng = np.random.default_rng(0)
    for k in range(100):
        est.update(rng.normal(0, 0.3, 30), None, k / 72)
    u = rng.normal(0, 0.3, 30)
    u[[3, 9, 17]] += 6.0
    report = est.update(u, None, 100 / 72)
    assert report.rejected[[3, 9, 17]].all() and report.rejected.sum() == 3
    report = est.update(rng.normal(0, 0.3, 30) + 6.0, None, 101 / 72)   # all of them moved
    assert report.rejected.sum() == 0 and report.n_used == 30


def test_moving_the_held_out_markers_read_out_moves_only_their_read_out():
    """After move_read_out, the markers that are not measurements read out where the new config puts
    them: the same numbers as an estimator of that config from the start (the reference), the state
    untouched."""
    from estimator import MembraneConfig, ModelParams

    rng = np.random.default_rng(3)
    n = 14
    r, phi = 60 * np.sqrt(rng.uniform(0.02, 0.8, n)), rng.uniform(-np.pi, np.pi, n)
    model = ModelParams(M=2, N=1, acquire_s=None)
    a = MembraneConfig.from_model(model, marker_r_mm=r, marker_phi=phi, radius_mm=60.0, measurement=tuple(range(10)))
    r2, phi2 = r.copy(), phi.copy()
    r2[10:], phi2[10:] = r[10:] * 0.9 + 1.0, phi[10:] + 0.1
    b = a.replace(marker_r_mm=r2, marker_phi=phi2)
    t = np.arange(120) / 72
    u = 2 * np.sin(2 * np.pi * 1.1 * t)[:, None] * rng.uniform(0.5, 1.0, 10) + rng.normal(0, 0.05, (120, 10))
    for backend in ("numba", "numpy"):
        moved, ref = MembraneEstimator(a, backend=backend), MembraneEstimator(b, backend=backend)
        for k in range(120):
            if k == 60:
                x = moved.x.copy()
                moved.move_read_out(b)
                np.testing.assert_array_equal(moved.x, x)
            pm, sm = moved.estimate(t[k], return_std=True)
            pr, sr = ref.estimate(t[k], return_std=True)
            if k >= 60:
                np.testing.assert_allclose(pm, pr, atol=1e-10)
                np.testing.assert_allclose(sm, sr, atol=1e-10)
            moved.update(u[k], None, t[k])
            ref.update(u[k], None, t[k])
        np.testing.assert_allclose(moved.deflection_at(moved.H_markers)[0], ref.deflection_at(ref.H_markers)[0],
                                   atol=1e-10)
    r3 = r2.copy()
    r3[0] += 1.0
    with pytest.raises(ValueError, match="not measurements, and only those"):
        moved.move_read_out(a.replace(marker_r_mm=r3))
