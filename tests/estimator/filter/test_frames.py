"""What a frame loop records (estimator/filter/frames.py): the two backends fill every field of the
FrameRecord with the same shapes and types, and the same numbers (1e-9), on a run with a gap, a
tracked fundamental and held-out markers."""

import dataclasses

import numpy as np

from estimator import FrameRecord, run_frames

from .test_kernel import _scenario


def test_both_backends_fill_the_record_alike():
    cfg, t, u = _scenario(F=300, frequency="track")
    records = [run_frames(cfg, t, u, backend=b, keep_covariance=True)[2] for b in ("numba", "numpy")]
    for f in dataclasses.fields(FrameRecord):
        a, b = (getattr(r, f.name) for r in records)
        if isinstance(a, np.ndarray):
            assert a.shape == b.shape and a.dtype == b.dtype, f.name
            if a.dtype.kind == "f":
                np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * max(np.nanmax(np.abs(b)), 1.0),
                                           err_msg=f.name)
            else:
                np.testing.assert_array_equal(a, b, err_msg=f.name)
        else:
            assert a == b, f.name
    assert records[0].t.shape == (300,) and records[0].posterior_mm.shape == (300, cfg.n_markers)
