"""The excitation's fundamentals in the filter: tracked (their deviations are states; the
reference moves when one leaves its bin, :meth:`FrequencyMixin.rebin`) and acquired (found in
the first seconds of measurements, :func:`estimator.online.frequency.find_fundamentals`, provisionally
after ``PROVISIONAL_S`` and finally after ``acquire_s``; the oscillators restart where a found one
disagrees with the filter's own). :class:`FrequencyMixin` is a part of :class:`estimator.MembraneEstimator`."""

from __future__ import annotations

import math

import numpy as np

from common.units import hz_to_rad_s
from estimator.online.frequency import CARDIAC_BAND_HZ, RESPIRATORY_BAND_HZ, find_fundamentals

#: Breathing needs more periods than a heartbeat to be found, s.
RESPIRATION_ACQUIRE_S = 15.0
#: With a longer ``acquire_s``, the cardiac fundamental is first looked for after this many seconds
#: (a provisional value the filter locks on and tracks from; three beats at 1 Hz, the fewest whose
#: spectrum resolves one), then found again from the whole ``acquire_s``.
PROVISIONAL_S = 3.0


class FrequencyMixin:
    """Tracked and acquired fundamentals of :class:`estimator.MembraneEstimator`."""

    @property
    def omegas(self) -> np.ndarray:
        """The fundamentals (cardiac, respiratory) now, rad/s: the reference plus the tracked
        deviations (the respiratory one is 0 without a respiratory series)."""
        om = self.omega_ref.copy()
        om[: self.n_freq] += self.x[self.n_base : self.n_base + self.n_freq]
        if not self.config.respiratory:
            om[1] = 0.0
        return om

    @property
    def omegas_std(self) -> np.ndarray:
        """Their standard deviations, rad/s (0 when not tracked)."""
        out = np.zeros(2)
        if self.n_freq:
            idx = np.arange(self.n_base, self.n_base + self.n_freq)
            out[: self.n_freq] = np.sqrt(np.maximum(self.P[idx, idx], 0.0))
        return out

    @property
    def state_prior_std(self) -> np.ndarray:
        """The prior standard deviation of every state: the first update's, to which a cold restart
        (the oscillators) and a long pause (the dynamic states) go back."""
        return self._prior_std

    def move_reference(self, omega_ref) -> None:
        """Move the transition tables' reference fundamentals (cardiac, respiratory; rad/s), the
        oscillators' phases and the frequency states kept (an external frequency tracker's step)."""
        self.omega_ref = np.array(omega_ref, dtype=np.float64)
        self._grid_omega = float(self.omega_ref[0])
        self._cached = None

    #: A tracked deviation moves the reference when it passes this many bins (``omega_bin``):
    #: with the reference on a fixed grid of bins, a deviation that hovers at a bin's edge does
    #: not move it back and forth (each move is a return to Python and, on a grid point not yet
    #: visited, new transition tables).
    REBIN_AT_BINS = 0.75

    @property
    def rebin_step(self) -> float:
        """The grid of the reference fundamentals, rad/s: ``omega_bin`` times the cardiac
        fundamental the excitation (re)started at (fixed until the next restart, so that the
        tables of a grid point are computed once), taken into the band the reference is kept in
        (a start far outside it, e.g. 1e-29 Hz, made a grid of 1e30 points to the band)."""
        lo, hi = self.rebin_band(0)
        return self.config.omega_bin * min(max(self._grid_omega, lo), hi)

    @property
    def rebin_threshold(self) -> float:
        """The tracked deviation, rad/s, beyond which :meth:`rebin` moves the reference."""
        return self.REBIN_AT_BINS * self.rebin_step

    def rebin_band(self, i: int = 0) -> tuple[float, float]:
        """The band the reference fundamental ``i`` (0 cardiac, 1 respiratory) is kept in, rad/s."""
        band = (CARDIAC_BAND_HZ, RESPIRATORY_BAND_HZ)[i]
        return hz_to_rad_s(0.8 * band[0]), hz_to_rad_s(1.2 * band[1])

    def rebin(self) -> None:
        """Move a reference fundamental when its tracked deviation passes :attr:`rebin_threshold`:
        to the point of the grid (:attr:`rebin_step`) nearest the estimate, the rest of the
        deviation kept as the state, so that the fundamental itself does not move. The transition
        tables follow, the oscillators' phases are untouched. The fundamentals are kept in their
        physiological bands (a filter that lost lock cannot run away)."""
        limit, step = self.rebin_threshold, self.rebin_step
        for i in range(self.n_freq):
            j = self.n_base + i
            if abs(self.x[j]) > limit:
                lo, hi = self.rebin_band(i)
                target = min(max(self.omega_ref[i] + self.x[j], lo), hi)
                ref = min(max(step * math.floor(target / step + 0.5), lo), hi)   # the kernel rounds alike
                self.omega_ref[i] = ref
                self.x[j] = target - ref

    def _acquire(self, t: float, u: np.ndarray, offered: np.ndarray | None = None) -> None:
        """Buffer the measurements (``u`` those used, ``offered`` all those offered, default
        ``u``) until the fundamentals can be found, then find them (:meth:`acquire`)."""
        self._acq_t.append(t)
        self._acq_u.append(np.array(u, dtype=np.float64))
        self._acq_o.append(np.array(u if offered is None else offered, dtype=np.float64))
        if t >= self.next_acquisition:
            self.acquire(t, np.array(self._acq_t), np.array(self._acq_u), np.array(self._acq_o))

    @property
    def next_acquisition(self) -> float:
        """When the fundamentals are next looked for, s (inf when they are found or given):
        ``PROVISIONAL_S`` after the first update for the cardiac one's provisional value (when
        ``acquire_s`` is longer), ``acquire_s`` for its final one, ``RESPIRATION_ACQUIRE_S`` for the
        respiratory one (breathing needs more periods), each then every second until found."""
        if all(self._acquired.values()):
            return np.inf
        if self._t_first is None:
            return np.inf
        c, t0, tried = self.config, self._t_first, self._last_try
        due = []
        if not self._acquired["cardiac"]:
            if self._provisional is None and PROVISIONAL_S < c.acquire_s:     # (retries don't delay the final)
                due.append(max(t0 + PROVISIONAL_S, tried["provisional"] + 1.0))
            due.append(max(t0 + c.acquire_s, tried["final"] + 1.0))
        if not self._acquired["respiratory"]:
            due.append(max(t0 + max(c.acquire_s, RESPIRATION_ACQUIRE_S), tried["final"] + 1.0))
        return min(due)

    def acquire(self, t: float, ts: np.ndarray, us: np.ndarray, offered: np.ndarray | None = None) -> None:
        """Find the fundamentals in the measurements ``us`` (F, n_measurement; NaN where not
        used) at times ``ts`` (all so far) and restart the oscillators there
        (:meth:`_restart_excitation`: the span's ``offered`` measurements, default ``us``, re-filtered),
        unless the cardiac one agrees with the filter's own (:meth:`agrees_with_found`): then what
        was learnt is kept.

        Where ``acquire_s`` is longer than ``PROVISIONAL_S``, the cardiac fundamental is first
        looked for after ``PROVISIONAL_S``, so that the filter locks early. A short span's
        spectrum resolves little, so that look is taken only where it is clear
        (:meth:`_provisional_outcome`): it agrees with the filter's own (the filter is locked
        from there), or it lies beyond half the span's resolution from it and is no harmonic of
        it (the oscillators restart there). Otherwise (a peak at the band's edge, a harmonic, a
        value within the resolution) nothing changes and the final acquisition decides. After a
        provisional value was taken, the final one restarts the oscillators only where it
        disagrees with the one tracked since by more than its own span resolves
        (:meth:`_final_agrees`): a wrong peak, not the drift the tracking has followed (the
        spectrum of a drifting heart gives the span's mean rate, the tracking the rate now)."""
        c = self.config
        span = t - self._t_first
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
            self._provisional = self._provisional_outcome(w, span)
            if self._provisional == "unclear":
                return
        self.acquisitions.append((t, found))
        new = self.omega_ref.copy()
        moved = None
        if need_c or first:
            if self._provisional == "taken" and need_c:
                agrees = self._final_agrees(w, span)
            else:
                agrees = self.agrees_with_found(0, w)
            if not agrees:
                new[0] = w
            elif self.n_freq == 0:                      # a fixed fundamental: the found one, the states kept
                moved = new.copy()
                moved[0] = w
            self._acquired["cardiac"] = need_c
        if need_r and (found.respiratory_hz is not None or span >= 2 * RESPIRATION_ACQUIRE_S):
            if found.respiratory_hz is not None:
                new[1] = hz_to_rad_s(found.respiratory_hz)
            self._acquired["respiratory"] = True
        if all(self._acquired.values()):
            self._acq_t, self._acq_u, self._acq_o = [], [], []
        span = (ts, us if offered is None else offered)
        if not np.array_equal(new, self.omega_ref):
            self._restart_excitation(new, span=span)
        elif moved is not None:
            self.move_reference(moved)
        if (need_c or first) and c.identify_mu and c.method == "augmented":
            self._identify_mu(w, *span)                 # at the provisional look and again at the final one

    def _identify_mu(self, omega_found: float, ts: np.ndarray, us: np.ndarray) -> None:
        """``mu`` identified from the acquisition span (:func:`estimator.online.material.identify_mu`, the
        filter started at the found cardiac fundamental); beyond :data:`estimator.online.material.MU_SWITCH`
        of the model's, with the evidence :data:`estimator.online.material.MU_EVIDENCE`, it becomes the
        model's, and the state is the span re-filtered with it (a restart of the excitation whose
        learning began at the span's start). Each look is recorded in :attr:`mu_identified`
        ``(t, mu of the model, mu found, switched)``."""
        from estimator.online.material import MU_EVIDENCE, MU_SWITCH, identify_mu

        c = self.config
        start = c.replace(omega=float(omega_found), omega_resp=float(self.omega_ref[1]) if c.respiratory else None)
        mu, gain, _ = identify_mu(start, ts, us)
        switch = mu is not None and abs(math.log(mu / c.mu)) > math.log1p(MU_SWITCH) and gain >= MU_EVIDENCE
        other = self._refiltered((ts, us), start.replace(mu=mu)) if switch else None   # None: kept
        self.mu_identified.append((self.t, c.mu, mu, other is not None))
        if other is None:
            return
        self.dynamics_before.append((self.t, self.dynamics))     # the predictions from earlier frames use it
        self.config, self.dynamics = c.replace(mu=mu), other.dynamics
        for name in ("_blocks", "_extra_cache"):                    # the kernel's tables of the old model
            if hasattr(self, name):
                setattr(self, name, {})
        self._last_blocks = None
        self._record_restart(float(ts[0]))
        self._take_state(other, start.omega)

    def _record_restart(self, learnt_from: float) -> None:
        """A restart of the excitation at this frame, what it restarted with learning from
        ``learnt_from`` (a frame's second restart, a switch of mu after new fundamentals, replaces
        the first's record)."""
        if self.restart_times and self.restart_times[-1] == self.t:
            self.restart_learnt_from[-1] = learnt_from
        else:
            self.n_restarts += 1
            self.restart_times.append(self.t)
            self.restart_learnt_from.append(learnt_from)

    def _take_state(self, other, grid_omega: float) -> None:
        """The state of the re-filtered ``other`` (in place: a compiled run holds these arrays) and
        its reference (it may have rebinned on the way, on the grid of ``grid_omega``)."""
        self.x[:], self.P[:] = other.x, other.P
        self.omega_ref = other.omega_ref.copy()
        self._grid_omega = float(grid_omega)
        self._prior_std = other.state_prior_std
        self._cached = None

    #: A found fundamental within this many of the filter's standard deviations of the one it
    #: tracks (or within one bin, ``omega_bin``) agrees with it: the oscillators learnt so far are
    #: kept (no restart, no transient, no unlocked periods).
    AGREE_STD = 3.0

    def agrees_with_found(self, i: int, omega_found: float) -> bool:
        """Whether fundamental ``i`` found by an acquisition (rad/s) agrees with the filter's own
        (tracked, or the reference at a fixed frequency): then it is not restarted."""
        now = float(self.omegas[i])
        tol = max(self.AGREE_STD * float(self.omegas_std[i]), self.config.omega_bin * now)
        return abs(omega_found - now) <= tol

    def _within_resolution(self, omega_found: float, span_s: float, ratios=(1.0,)) -> bool:
        """Whether ``omega_found`` (rad/s) lies within half the spectral resolution of a span of
        ``span_s`` seconds, ``1 / (2 span_s)`` Hz, of one of ``ratios`` times the filter's own."""
        now = float(self.omegas[0])
        return any(abs(omega_found - r * now) <= math.pi / span_s for r in ratios)

    def _provisional_outcome(self, omega_found: float, span_s: float) -> str:
        """What a provisional cardiac fundamental (rad/s) from ``span_s`` seconds is: ``'taken'``
        where it agrees with the filter's own (:meth:`agrees_with_found`) or lies beyond half the
        span's spectral resolution from it and from twice, three times, a half and a third of it;
        else ``'unclear'`` (within the resolution, or a harmonic: a short spectrum leaves the
        harmonic ambiguous, and a subharmonic was found at 3 s for a 1.47 Hz heart)."""
        if self.agrees_with_found(0, omega_found):
            return "taken"
        return "unclear" if self._within_resolution(omega_found, span_s, (1, 2, 3, 1 / 2, 1 / 3)) else "taken"

    def _final_agrees(self, omega_found: float, span_s: float) -> bool:
        """Whether the final acquisition's cardiac fundamental (rad/s), from ``span_s`` seconds,
        agrees with the one tracked since the provisional one: as :meth:`agrees_with_found`, or
        within half the spectrum's resolution over the span."""
        return self.agrees_with_found(0, omega_found) or self._within_resolution(omega_found, span_s)

    def _refiltered(self, span, start=None):
        """The span ``(ts, us)`` re-filtered by a filter of ``start`` (default this model at the
        current reference), or None: with the setpoint method, an empty span, a span that does not
        end now, or one whose tracking ran off: a cardiac fundamental at the span's end beyond half
        the span's spectral resolution from the one it started at (a cold start's tracking can be
        pulled away before the oscillators are learnt; a heart's drift within the span is far less)."""
        from estimator.online.material import refilter

        c = self.config
        ts, us = np.asarray(span[0], np.float64), np.asarray(span[1], np.float64)
        if c.method != "augmented" or not ts.size or ts.size != us.shape[0]:
            return None
        if start is None:
            start = c.replace(omega=float(self.omega_ref[0]),
                              omega_resp=float(self.omega_ref[1]) if c.respiratory else c.omega_resp)
        other = refilter(start, ts, us, self.backend)
        if other.t is None or abs(other.t - self.t) > 1e-9 * max(1.0, abs(self.t)):
            return None
        if abs(float(other.omegas[0]) - start.omega) > math.pi / max(ts[-1] - ts[0], 1e-9):
            return None
        return other

    def _restart_excitation(self, omega_ref: np.ndarray, span=None) -> None:
        """New reference fundamentals: with the measurements of the span so far, ``span = (ts,
        us)``, the state is theirs re-filtered from the span's start by a filter of this model at
        these fundamentals (:meth:`_refiltered`): the oscillators learnt over the span. Without a
        span, or where it cannot be re-filtered, the oscillator and frequency states go back to
        their prior (the filter learns the series again), the modes kept."""
        self.omega_ref = np.asarray(omega_ref, dtype=np.float64)
        self._grid_omega = float(self.omega_ref[0])
        self._cached = None
        other = None if span is None or self.t is None else self._refiltered(span)
        if other is not None:
            self._record_restart(float(span[0][0]))
            self._take_state(other, self.omega_ref[0])
            return
        self._record_restart(self.t)
        nb = self._nb
        self.x[nb:] = 0.0
        if self._nf > nb:
            self.P[nb:, :] = 0.0
            self.P[:, nb:] = 0.0
            std = self._prior_std.copy()
            std[self.n_base : self.static_start] = self._frequency_prior_std()
            idx = np.arange(nb, self._nf)
            self.P[idx, idx] = std[nb : self._nf] ** 2
