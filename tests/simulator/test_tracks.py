"""Closed-form tracks files against their closed form."""

import numpy as np
from scipy.special import j0, jn_zeros

from formats import load_tracks
from simulator.tracks import write_fundamental_mode_tracks


def test_the_tracks_are_the_fundamental_mode_in_the_frame(tmp_path):
    u, frame = write_fundamental_mode_tracks(tmp_path / "t.npz", F=50, n=12, missing=0.3, seed=1)
    tracks = load_tracks(tmp_path / "t.npz")
    xy, defl = frame.to_membrane(tracks.position_mm)
    seen = np.isfinite(defl)
    assert 0.5 < seen.mean() < 0.9
    r = np.hypot(xy[..., 0], xy[..., 1])
    t = tracks.t[:, None]
    closed = 8.0 * np.sin(2 * np.pi * 0.653 * t) * j0(jn_zeros(0, 1)[0] * r / 60.0)
    np.testing.assert_allclose(defl[seen], closed[seen], atol=1e-9)
    np.testing.assert_allclose(defl[seen], u[seen], atol=1e-9)
