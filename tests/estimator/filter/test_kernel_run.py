"""The whole run's compiled frame loop (estimator/kernel_run.py): its rebins on the grid of the
reference frequency. That it equals the numpy path is tested in test_compiled_run.py."""

import numpy as np
import pytest

from estimator import run_filter
from estimator.filter import kernel

from .test_kernel import _scenario

pytestmark = pytest.mark.skipif(not kernel.HAVE_NUMBA, reason="numba is not installed: the numpy path runs alone")


def test_rebins_to_the_grid_stay_in_the_kernel(monkeypatch):
    """A tracked frequency rebins many times in this scenario (its default bins); the references
    are points of the grid (rebin_step), the run equals the numpy path (above, on finer bins
    too), and most rebins are made inside the compiled loop: far fewer returns to Python than
    moves of the reference."""
    from estimator.filter import kernel_run

    cfg, t, u = _scenario(frequency="track")
    calls = []
    run = kernel_run.run_chunk

    def counted(*args):
        out = run(*args)
        calls.append(out[1])
        return out

    monkeypatch.setattr(kernel_run, "run_chunk", counted)
    res = run_filter(cfg, t, u, horizons_s=(0.05,), backend="numba")
    moves = int((np.diff(res.omega_ref[:, 0]) != 0).sum())
    step = cfg.omega_bin * cfg.omega
    on_grid = res.omega_ref[1:, 0][np.diff(res.omega_ref[:, 0]) != 0] / step
    assert moves >= 50
    np.testing.assert_allclose(on_grid, np.round(on_grid), atol=1e-9)
    assert calls.count(1) < moves / 4, (calls.count(1), moves)
