"""Closed-form tracks files: a membrane moving in its fundamental mode, for tests and benchmarks
that need a tracks file whose every deflection is known exactly (no renderer, no physics)."""

from __future__ import annotations

import numpy as np

from estimator import ModalBasis
from formats import MembraneFrame, Tracks, save_tracks

__all__ = ["write_fundamental_mode_tracks"]


def write_fundamental_mode_tracks(path, F: int = 300, fps: float = 72.0, n: int = 40, missing: float = 0.5,
                                  seed: int = 0):
    """Write a tracks file of ``n`` markers on a 60 mm membrane moving in its fundamental mode
    ``8 sin(2 pi 0.653 t) J_0(c_01 r / a)`` mm, seen through a tilted frame, ``missing`` of the
    positions NaN at random. Returns ``(u, frame)``: the true deflections (F, n) and the frame."""
    rng = np.random.default_rng(seed)
    a = 60.0
    frame = MembraneFrame.from_plane([3.0, -2.0, 300.0], [0.1, -0.2, -1.0], a)
    r = a * np.sqrt(rng.uniform(0.02, 0.8, n))
    phi = rng.uniform(-np.pi, np.pi, n)
    t = np.arange(F) / fps
    shape = ModalBasis(1, 0, a).values(r, phi)[:, 0]
    u = 8.0 * np.sin(2 * np.pi * 0.653 * t)[:, None] * shape[None, :]
    xy = np.column_stack([r * np.cos(phi), r * np.sin(phi)])
    pos = frame.to_world(np.broadcast_to(xy, (F, n, 2)), u)
    pos[rng.uniform(size=(F, n)) < missing] = np.nan
    save_tracks(path, Tracks(t, pos, frame))
    return u, frame
