"""What a frame loop records, and what it asks of a run's online decisions: shared by the two
backends (:func:`estimator.filter.loop.step_frames`, :func:`estimator.filter.compiled.run_compiled`).

- :class:`FrameRecord`: the per-frame outputs of a run;
- :class:`Online`: the protocol of a run's online decisions (:class:`estimator.online.Acquisition`);
- :data:`Measure`: the callback that measures a frame with the prior (the model-guided tracking);
- :class:`StoreTooLarge`: a smoother store refused before it is allocated.

    est, online, record = run_frames(config, t, measured, new_online=Acquisition)
    record.posterior_mm[k]
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

__all__ = ["FrameRecord", "Measure", "Online", "StoreTooLarge"]


#: ``measure(k, prior_mm, prior_std_mm) -> deflection of every marker at frame k (NaN where missing)``
Measure = Callable[[int, np.ndarray, np.ndarray], np.ndarray]


class StoreTooLarge(ValueError):
    """The numpy path's smoother store (three (F, n, n) arrays) would need more than the store's
    ``max_bytes``: refused before it is allocated."""


class Online(Protocol):
    """What a frame loop asks of a run's online decisions (:class:`estimator.online.Acquisition`)."""

    def next_due(self, est) -> float:
        """When a decision is next due, s (inf: none)."""

    def offer(self, est, t: float, used: np.ndarray, offered: np.ndarray, *, decide: bool = True) -> bool:
        """A frame's measurements after its update (``used`` those that entered the filter, NaN
        elsewhere; ``offered`` all that were offered); True where the state was restarted.
        ``decide=False``: kept only, no decision taken (a live run takes it on a copy)."""

    def decide(self, est, t: float, ts: np.ndarray, used: np.ndarray,
               offered: np.ndarray) -> bool:
        """A decision due at ``t`` over the segment's measurements so far (F, n_measurement);
        True where the state was restarted."""


@dataclass(frozen=True, eq=False)
class FrameRecord:
    """What a frame loop recorded, frame by frame (F frames, n_markers markers; the markers not
    read out are NaN). The fields of :class:`estimator.run.filter_run.FilterRun` of the same names.
    ``health`` and ``health_events`` are the health monitor's codes and diverged episodes."""

    t: np.ndarray
    prior_mm: np.ndarray
    prior_std_mm: np.ndarray
    posterior_mm: np.ndarray
    posterior_std_mm: np.ndarray
    used: np.ndarray
    rejected: np.ndarray
    log_likelihood: np.ndarray
    nis: np.ndarray
    states: np.ndarray
    alpha_cov: np.ndarray | None
    omega_hz: np.ndarray
    omega_std_hz: np.ndarray
    omega_ref: np.ndarray
    health: np.ndarray
    health_events: tuple
