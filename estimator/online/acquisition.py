"""The acquisition: the excitation's fundamentals found in the first seconds of a run's
measurements (:func:`estimator.online.frequency.find_fundamentals`, provisionally after
``PROVISIONAL_S`` and finally after ``acquire_s``), the oscillators restarted where a found one
disagrees with the filter's own, the span re-filtered there, and ``mu`` identified
(:mod:`estimator.online.material`).

:class:`Acquisition` is a run's component, beside the step object: the frame loops
(:func:`estimator.filter.loop.run_frames`) hand it each frame's measurements (:meth:`Acquisition.offer`)
or, in the compiled loop, the segment's so far where a look is due (:meth:`Acquisition.decide`), and it
asks the estimator for the restarts it decides (:meth:`estimator.MembraneEstimator.restart_excitation`,
:meth:`~estimator.MembraneEstimator.take_state`, :meth:`~estimator.MembraneEstimator.switch_model`).
It keeps the record of what it did, which the run's predictions ahead and ``locked`` read::

    est, acquisition, record = run_frames(config, t, measured, new_online=Acquisition)
    acquisition.restart_times, acquisition.mu_identified
"""

from __future__ import annotations

import math

import numpy as np

from common.units import hz_to_rad_s
from estimator.model.config import MembraneConfig
from estimator.online.frequency import find_fundamentals
from estimator.online.material import MU_EVIDENCE, MU_SWITCH, identify_mu, refilter

__all__ = ["AGREE_STD", "Acquisition", "PROVISIONAL_S", "RESPIRATION_ACQUIRE_S"]


#: Breathing needs more periods than a heartbeat to be found, s.
RESPIRATION_ACQUIRE_S = 15.0
#: With a longer ``acquire_s``, the cardiac fundamental is first looked for after this many seconds
#: (a provisional value the filter locks on and tracks from; three beats at 1 Hz, the fewest whose
#: spectrum resolves one), then found again from the whole ``acquire_s``.
PROVISIONAL_S = 3.0
#: A found fundamental within this many of the filter's standard deviations of the one it
#: tracks (or within one bin, ``omega_bin``) agrees with it: the oscillators learnt so far are
#: kept (no restart, no transient, no unlocked periods).
AGREE_STD = 3.0


class Acquisition:
    """The acquisition of one run (see the module docstring).

    Parameters
    ----------
    config : MembraneConfig
        The run's model: ``acquire_s`` (None: the fundamentals are given, nothing is acquired),
        ``respiratory``, ``identify_mu``, ``method``.

    Attributes
    ----------
    acquisitions : list of (t, Fundamentals)
        Each acquisition that found the fundamentals.
    restart_times, restart_learnt_from : list of float
        Each restart of the excitation's states, and when what it restarted with began learning
        (the span's start where the span was re-filtered).
    mu_identified : list of (t, mu, mu found, switched)
        Each identification of ``mu``.
    dynamics_before : list of (t, MembraneDynamics)
        The model before each switch of ``mu`` (the predictions from earlier frames use it).
    """

    def __init__(self, config: MembraneConfig):
        c = self.config = config
        self.acquisitions: list = []
        self.n_restarts = 0
        self.restart_times: list = []
        self.restart_learnt_from: list = []
        self.mu_identified: list = []
        self.dynamics_before: list = []
        self._acquired = {"cardiac": c.acquire_s is None, "respiratory": c.acquire_s is None or not c.respiratory}
        self._provisional: str | None = None           # the provisional look: 'taken', 'unclear' or not yet
        self._last_try = {"provisional": -np.inf, "final": -np.inf}     # the looks' last tries
        self._segment: float | None = None              # the segment the buffers are of
        self._acq_t: list[float] = []
        self._acq_u: list[np.ndarray] = []              # the measurements used, and those offered (_acq_o)
        self._acq_o: list[np.ndarray] = []

    @property
    def done(self) -> bool:
        """Whether every fundamental is found (or was given)."""
        return all(self._acquired.values())

    @property
    def provisional(self) -> str | None:
        """The provisional look's outcome: ``'taken'``, ``'unclear'`` or None (not yet)."""
        return self._provisional

    def assume_provisional_taken(self) -> None:
        """As if a provisional value had been taken and tracked since (the final look's rule is
        then :meth:`final_agrees`): for a run resumed from a state that tracked it."""
        self._provisional = "taken"

    # ------------------------------------------------------------------ when
    def next_due(self, est) -> float:
        """When the fundamentals are next looked for, s (inf when they are found or given):
        ``PROVISIONAL_S`` after the segment's first update for the cardiac one's provisional value
        (when ``acquire_s`` is longer), ``acquire_s`` for its final one, ``RESPIRATION_ACQUIRE_S``
        for the respiratory one (breathing needs more periods), each then every second until found."""
        t0 = est.segment_start
        if self.done or t0 is None:
            return np.inf
        c, tried = self.config, self._last_try
        due = []
        if not self._acquired["cardiac"]:
            if self._provisional is None and PROVISIONAL_S < c.acquire_s:     # (retries don't delay the final)
                due.append(max(t0 + PROVISIONAL_S, tried["provisional"] + 1.0))
            due.append(max(t0 + c.acquire_s, tried["final"] + 1.0))
        if not self._acquired["respiratory"]:
            due.append(max(t0 + max(c.acquire_s, RESPIRATION_ACQUIRE_S), tried["final"] + 1.0))
        return min(due)

    def offer(self, est, t: float, used: np.ndarray, offered: np.ndarray, *, decide: bool = True) -> bool:
        """A frame's measurements after its update (``used`` those the filter used, NaN elsewhere;
        ``offered`` all those offered), buffered since the segment's start until the fundamentals
        can be found, then :meth:`decide`. True where the excitation's states were restarted.
        ``decide=False`` buffers only (a live run decides on a copy beside its frame path,
        :class:`estimator.run.live.LiveFilter`)."""
        if self.done:
            return False
        if est.segment_start != self._segment:          # a new segment (a pause, a reset): a spectrum
            self._segment = est.segment_start           # across it means nothing
            self._acq_t, self._acq_u, self._acq_o = [], [], []
        self._acq_t.append(t)
        self._acq_u.append(np.array(used, dtype=np.float64))
        self._acq_o.append(np.array(offered, dtype=np.float64))
        if not decide or t < self.next_due(est):
            return False
        return self.decide(est, t, np.array(self._acq_t), np.array(self._acq_u), np.array(self._acq_o))

    # ------------------------------------------------------------------ what
    def decide(self, est, t: float, ts: np.ndarray, us: np.ndarray, offered: np.ndarray | None = None) -> bool:
        """Find the fundamentals in the measurements ``us`` (F, n_measurement; NaN where not
        used) at times ``ts`` (the segment's so far) and restart the oscillators of ``est`` there
        (the span's ``offered`` measurements, default ``us``, re-filtered), unless the cardiac one
        agrees with the filter's own (:meth:`agrees_with_found`): then what was learnt is kept.
        True where the excitation's states were restarted.

        Where ``acquire_s`` is longer than ``PROVISIONAL_S``, the cardiac fundamental is first
        looked for after ``PROVISIONAL_S``, so that the filter locks early. A short span's
        spectrum resolves little, so that look is taken only where it is clear
        (:meth:`provisional_outcome`): it agrees with the filter's own (the filter is locked
        from there), or it lies beyond half the span's resolution from it and is no harmonic of
        it (the oscillators restart there). Otherwise (a peak at the band's edge, a harmonic, a
        value within the resolution) nothing changes and the final acquisition decides. After a
        provisional value was taken, the final one restarts the oscillators only where it
        disagrees with the one tracked since by more than its own span resolves
        (:meth:`final_agrees`): a wrong peak, not the drift the tracking has followed (the
        spectrum of a drifting heart gives the span's mean rate, the tracking the rate now)."""
        before = self.n_restarts
        self._decide(est, t, ts, us, offered)
        return self.n_restarts != before

    def _decide(self, est, t, ts, us, offered) -> None:
        c = self.config
        span = t - est.segment_start
        need_c = not self._acquired["cardiac"] and span >= c.acquire_s
        first = not self._acquired["cardiac"] and self._provisional is None and PROVISIONAL_S <= span < c.acquire_s
        need_r = not self._acquired["respiratory"] and span >= max(c.acquire_s, RESPIRATION_ACQUIRE_S)
        self._last_try["final" if need_c or need_r else "provisional"] = t
        if not (need_c or need_r or first):
            return
        # a cardiac peak only at the band's edge is not one yet: looked for again a second later,
        # up to twice the acquisition's span (then the edge is taken: a heart that slow)
        edge = "raise" if first or (need_c and span < 2 * c.acquire_s) else "clip"
        try:
            found = find_fundamentals(ts, us, cardiac_at_edge=edge, refine_cardiac=need_c or first)
        except ValueError:
            return                                      # too little data yet, or no peak in the band: later
        w = hz_to_rad_s(found.cardiac_hz)
        if first:
            self._provisional = self.provisional_outcome(est, w, span)
            if self._provisional == "unclear":
                return
        self.acquisitions.append((t, found))
        new = est.omega_ref.copy()
        moved = None
        if need_c or first:
            if self._provisional == "taken" and need_c:
                agrees = self.final_agrees(est, w, span)
            else:
                agrees = self.agrees_with_found(est, 0, w)
            if not agrees:
                new[0] = w
            elif est.n_freq == 0:                       # a fixed fundamental: the found one, the states kept
                moved = new.copy()
                moved[0] = w
            self._acquired["cardiac"] = need_c
        if need_r and (found.respiratory_hz is not None or span >= 2 * RESPIRATION_ACQUIRE_S):
            if found.respiratory_hz is not None:
                new[1] = hz_to_rad_s(found.respiratory_hz)
            self._acquired["respiratory"] = True
        if self.done:
            self._acq_t, self._acq_u, self._acq_o = [], [], []
        span = (ts, us if offered is None else offered)
        if not np.array_equal(new, est.omega_ref):
            self._restart_excitation(est, new, span)
        elif moved is not None:
            est.move_reference(moved)
        if (need_c or first) and c.identify_mu and c.method == "augmented":
            self._identify_mu(est, w, *span)            # at the provisional look and again at the final one

    def _identify_mu(self, est, omega_found: float, ts: np.ndarray, us: np.ndarray) -> None:
        """``mu`` identified from the acquisition span (:func:`estimator.online.material.identify_mu`,
        the filter started at the found cardiac fundamental); beyond :data:`MU_SWITCH` of the
        model's, with the evidence :data:`MU_EVIDENCE`, it becomes the model's, and the state is the
        span re-filtered with it (a restart of the excitation whose learning began at the span's
        start). Each look is recorded in :attr:`mu_identified` ``(t, mu of the model, mu found, switched)``."""
        c = est.config
        start = c.replace(omega=float(omega_found), omega_resp=float(est.omega_ref[1]) if c.respiratory else None)
        mu, gain, _ = identify_mu(start, ts, us)
        switch = mu is not None and abs(math.log(mu / c.mu)) > math.log1p(MU_SWITCH) and gain >= MU_EVIDENCE
        other = self._refiltered(est, (ts, us), start.replace(mu=mu)) if switch else None   # None: kept
        self.mu_identified.append((est.t, c.mu, mu, other is not None))
        if other is None:
            return
        self.dynamics_before.append((est.t, est.dynamics))     # the predictions from earlier frames use it
        est.switch_model(c.replace(mu=mu), other.dynamics)
        self._record_restart(est.t, float(ts[0]))
        est.take_state(other, start.omega)

    def _record_restart(self, t: float, learnt_from: float) -> None:
        """A restart of the excitation at ``t``, what it restarted with learning from
        ``learnt_from`` (a frame's second restart, a switch of mu after new fundamentals, replaces
        the first's record)."""
        if self.restart_times and self.restart_times[-1] == t:
            self.restart_learnt_from[-1] = learnt_from
        else:
            self.n_restarts += 1
            self.restart_times.append(t)
            self.restart_learnt_from.append(learnt_from)

    # ---------------------------------------------------------------- rules
    def agrees_with_found(self, est, i: int, omega_found: float) -> bool:
        """Whether fundamental ``i`` found by an acquisition (rad/s) agrees with the filter's own
        (tracked, or the reference at a fixed frequency): then it is not restarted."""
        now = float(est.omegas[i])
        tol = max(AGREE_STD * float(est.omegas_std[i]), self.config.omega_bin * now)
        return abs(omega_found - now) <= tol

    @staticmethod
    def _within_resolution(est, omega_found: float, span_s: float, ratios=(1.0,)) -> bool:
        """Whether ``omega_found`` (rad/s) lies within half the spectral resolution of a span of
        ``span_s`` seconds, ``1 / (2 span_s)`` Hz, of one of ``ratios`` times the filter's own."""
        now = float(est.omegas[0])
        return any(abs(omega_found - r * now) <= math.pi / span_s for r in ratios)

    def provisional_outcome(self, est, omega_found: float, span_s: float) -> str:
        """What a provisional cardiac fundamental (rad/s) from ``span_s`` seconds is: ``'taken'``
        where it agrees with the filter's own (:meth:`agrees_with_found`) or lies beyond half the
        span's spectral resolution from it and from twice, three times, a half and a third of it;
        else ``'unclear'`` (within the resolution, or a harmonic: a short spectrum leaves the
        harmonic ambiguous, and a subharmonic was found at 3 s for a 1.47 Hz heart)."""
        if self.agrees_with_found(est, 0, omega_found):
            return "taken"
        ratios = (1, 2, 3, 1 / 2, 1 / 3)
        return "unclear" if self._within_resolution(est, omega_found, span_s, ratios) else "taken"

    def final_agrees(self, est, omega_found: float, span_s: float) -> bool:
        """Whether the final acquisition's cardiac fundamental (rad/s), from ``span_s`` seconds,
        agrees with the one tracked since the provisional one: as :meth:`agrees_with_found`, or
        within half the spectrum's resolution over the span."""
        return self.agrees_with_found(est, 0, omega_found) or self._within_resolution(est, omega_found, span_s)

    # -------------------------------------------------------------- restarts
    def _refiltered(self, est, span, start=None):
        """The span ``(ts, us)`` re-filtered by a filter of ``start`` (default the estimator's model
        at its current reference), or None: with the setpoint method, an empty span, a span that
        does not end now, or one whose tracking ran off: a cardiac fundamental at the span's end
        beyond half the span's spectral resolution from the one it started at (a cold start's
        tracking can be pulled away before the oscillators are learnt; a heart's drift within the
        span is far less)."""
        c = est.config
        ts, us = np.asarray(span[0], np.float64), np.asarray(span[1], np.float64)
        if c.method != "augmented" or not ts.size or ts.size != us.shape[0]:
            return None
        if start is None:
            start = c.replace(omega=float(est.omega_ref[0]),
                              omega_resp=float(est.omega_ref[1]) if c.respiratory else c.omega_resp)
        other = refilter(start, ts, us, est.backend)
        if other.t is None or abs(other.t - est.t) > 1e-9 * max(1.0, abs(est.t)):
            return None
        if abs(float(other.omegas[0]) - start.omega) > math.pi / max(ts[-1] - ts[0], 1e-9):
            return None
        return other

    def _restart_excitation(self, est, omega_ref: np.ndarray, span) -> None:
        """New reference fundamentals: with the measurements of the span so far, ``span = (ts,
        us)``, the state is theirs re-filtered from the span's start by a filter of this model at
        these fundamentals (:meth:`_refiltered`): the oscillators learnt over the span. Where it
        cannot be re-filtered, a cold restart (:meth:`estimator.MembraneEstimator.restart_excitation`)."""
        est.move_reference(omega_ref)
        other = None if est.t is None else self._refiltered(est, span)
        if other is not None:
            self._record_restart(est.t, float(span[0][0]))
            est.take_state(other, est.omega_ref[0])
            return
        self._record_restart(est.t, est.t)
        est.restart_excitation(omega_ref)
