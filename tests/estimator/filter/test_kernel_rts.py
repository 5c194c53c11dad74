"""The compiled RTS backward pass (estimator/kernel_rts.py) equals the numpy smoother."""

import numpy as np
import pytest

from estimator import MembraneEstimator
from estimator.model.simulate import sample_model
from estimator.run.smoother import smooth
from tests.estimator.run.test_smoother import _config


@pytest.mark.parametrize("case", ["fixed", "tracked", "acquired", "agreeing", "paused", "chunked", "material"])
def test_compiled_smoother_equals_the_numpy_smoother(case, monkeypatch):
    """The compiled forward run keeps the smoother's quantities and the compiled backward pass
    gives the numpy smoother's numbers (frame by frame filter, scipy solves) to 1e-9: at fixed
    frequency, with a tracked frequency that leaves its bin (rebins), with an acquisition of the
    fundamental (a new segment), with acquisitions that agree with the tracked fundamental (a
    provisional one at 3 s and the final one at 6 s: no new segment in either), across a pause longer than max_gap_s (a new segment), and over
    chunks of 40 frames with a tracked frequency that moves the reference from chunk to chunk,
    so that the chunks have their own transition tables (the stores index each of them), and
    with mu identified at the acquisition (a membrane of 1500, a model of 950: a new model from
    there, a new segment)."""
    from estimator import Acquisition
    from estimator.filter import compiled as compiled_run
    from estimator.filter.kernel import HAVE_NUMBA

    if not HAVE_NUMBA:
        pytest.fail("numba is a dependency of the project (pyproject.toml)")
    kw = dict(frequency="track", sigma_omega=0.3) if case in ("tracked", "acquired", "agreeing", "chunked") else {}
    cfg = _config(n=12, sigma_theta=0.3, **kw)
    if case == "material":
        cfg = cfg.replace(mu=1500.0)
    t = np.arange(700 if case == "material" else 500) / 72
    if case == "paused":
        t[250:] += 8.0                                   # beyond the default max_gap_s of 5 s
    if case == "chunked":
        monkeypatch.setattr(compiled_run, "CHUNK_FRAMES", 40)
    measured, _ = sample_model(cfg, t, rng=4, missing=0.4)
    if case == "tracked":
        cfg = cfg.replace(omega=cfg.omega * 1.03)        # starts 3 % off: the tracked deviation leaves its bin
    if case == "acquired":
        cfg = cfg.replace(omega=cfg.omega * 1.05, acquire_s=3.0)
    if case == "agreeing":
        cfg = cfg.replace(acquire_s=6.0)
    if case == "material":
        cfg = cfg.replace(mu=950.0, acquire_s=6.0)
    a = smooth(cfg, t, measured, keep_alpha_cov=True, backend="numba")
    if case == "chunked":                                # the tables of more than one chunk were used
        store: dict = {}
        compiled_run.run_compiled(MembraneEstimator(cfg), t, measured, online=Acquisition(cfg), store=store)
        assert store["tab"].max() >= store["Bd"].shape[0] // 2 > 0 and np.abs(store["Df"]).max() > 0
    b = smooth(cfg, t, measured, keep_alpha_cov=True, backend="numpy")
    assert a.segments == b.segments
    if case in ("acquired", "paused", "material"):
        assert len(a.segments) == 2
    if case == "agreeing":
        assert len(a.segments) == 1
    scale = np.abs(b.states).max(axis=0) + 1e-300
    np.testing.assert_allclose(a.states / scale, b.states / scale, atol=1e-9, rtol=0)
    np.testing.assert_allclose(a.mean_mm, b.mean_mm, atol=1e-9, rtol=0)
    np.testing.assert_allclose(a.std_mm, b.std_mm, atol=1e-9, rtol=1e-9)
    np.testing.assert_allclose(a.alpha_cov, b.alpha_cov, atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_smoothed_fundamental_does_not_step_where_the_reference_moves(backend):
    """A rebin moves a tracked fundamental's reference and keeps the rest as the state: the
    fundamental itself (reference + deviation) does not move. The smoothed fundamental must not
    step there either. Comparing the new frame's smoothed deviation with its prior's deviation
    from the old reference made it step by about the reference's step (median 0.84 of it on this
    run); now the step at a rebin is of the size of any other frame's (median 0.04 of the
    reference's step)."""
    from estimator import MembraneEstimator
    from estimator.run.smoother import filter_and_smooth

    cfg = _config(n=12, sigma_theta=0.3, frequency="track", sigma_omega=0.3)
    t = np.arange(500) / 72
    measured, _ = sample_model(cfg, t, rng=4, missing=0.4)
    cfg = cfg.replace(omega=cfg.omega * 1.03)
    run, _ = filter_and_smooth(cfg, t, measured, horizons_s=())
    sm = smooth(cfg, t, measured, backend=backend)
    ref = run.omega_ref[:, 0]
    moved = np.flatnonzero(np.diff(ref) != 0) + 1           # frames whose update moved the reference
    assert moved.size > 50
    fundamental = ref + sm.states[:, MembraneEstimator(cfg).n_base]
    ratio = np.abs(np.diff(fundamental))[moved - 1] / np.abs(np.diff(ref))[moved - 1]
    assert np.median(ratio) < 0.2
