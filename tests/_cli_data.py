"""Small synthetic inputs shared by tests of several packages."""

import numpy as np


def write_synthetic_tracks(path, F=300, fps=72.0, n=40, missing=0.5, seed=0):
    """A membrane moving in its fundamental mode, seen through a tilted frame (closed form)."""
    from estimator import ModalBasis
    from formats import MembraneFrame, Tracks, save_tracks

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
