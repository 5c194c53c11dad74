"""Vision results against a truth: matching, detection rate, hidden measured, swaps (by construction)."""

import numpy as np

from formats import MembraneFrame, Truth
from vision.accuracy import match_markers_to_truth, tracking_accuracy


def _truth(F=5):
    frame = MembraneFrame.from_plane([0.0, 0.0, 300.0], [0.0, 0.0, -1.0], 60.0)
    xy = np.array([[0.0, 0.0], [20.0, 0.0], [0.0, 25.0], [-30.0, -10.0]])
    u = np.outer(np.linspace(0, 2, F), [1.0, 0.5, 0.2, 0.1])
    pos = frame.to_world(np.broadcast_to(xy, (F, 4, 2)), u)
    vis = np.ones((F, 4), bool)
    vis[2, 1] = False
    return Truth(np.arange(F) / 72, 60.0, frame.center_mm, frame.normal, frame.x_axis, xy, pos, u, vis, vis.copy(),
                 {}), frame


def test_counts_by_construction():
    truth, frame = _truth()
    # our markers in another order, one not in the truth
    ours = np.array([[20.1, 0.0], [0.0, 0.0], [0.0, 24.8], [45.0, 45.0]])
    ids = match_markers_to_truth(frame, ours, truth)
    assert ids.tolist() == [1, 0, 2, -1]
    pos = np.full((5, 4, 3), np.nan)
    pos[:, 0] = truth.position_mm[:, 1] + [0.1, 0, 0]       # 0.1 mm off
    pos[:, 1] = truth.position_mm[:, 0]
    pos[3, 2] = truth.position_mm[3, 0]                      # a swap: marker 2 measured where true marker 0 is
    acc = tracking_accuracy(frame, ours, pos, truth)
    # measured: 5 + 5 + 1 = 11 marker-frames of matched markers; true marker 1 was hidden in frame 2
    assert acc["marker_frames"] == 11 and acc["hidden_measured"] == 1
    assert acc["swaps"] == 1 and acc["markers_unmatched"] == 1
    # visible in both: frames x matched markers (15) less the hidden one; measured among them: 10 + 1 - 1
    assert acc["detection_rate"] == np.float64(10 / 14)
    assert abs(acc["median_error_mm"] - 0.1) < 1e-9
