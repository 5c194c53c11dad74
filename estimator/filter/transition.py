"""The transition of the filter's whole state over a step.

The membrane model's transition (Eq. (14), :class:`estimator.model.dynamics.MembraneDynamics`),
extended by the tracked frequencies (the extended filter's Jacobian columns) and the static
states: in the compiled kernel's block layout (cached per step and reference fundamentals) or
dense for the numpy path. :class:`TransitionTables` is held by
:class:`estimator.filter.estimator.MembraneEstimator`, one per model::

    tables = TransitionTables(config, dynamics, layout)
    Bd, C, D, Q = tables.blocks(dt, omega_ref)      # NotBlockStructured where the modes couple
    Phi, Q = tables.dense(dt, omega_ref, x)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimator.model import blocks
from estimator.model.dynamics import shared_entry

__all__ = ["StateLayout", "TransitionTables"]


@dataclass(frozen=True)
class StateLayout:
    """Where each group of states lies in the filter's state vector.

    ``(alpha, alpha', z)`` (the model's ``n_base`` states: ``n_ef`` modal amplitudes, their
    rates, ``n_z`` oscillator states), then ``n_freq`` tracked fundamentals' deviations and
    ``n_rate`` of their rates, then ``n_static`` static states (marker offsets, the residual
    frame) from ``static_start`` on. ``n_filtered`` states are the filter's (all of them with the
    ``augmented`` method; ``(alpha, alpha')`` with ``setpoint``).
    """

    n_ef: int
    n_z: int
    n_freq: int
    n_rate: int
    n_static: int
    augmented: bool

    @property
    def n_modal(self) -> int:
        """``(alpha, alpha')``: twice the eigenfunctions."""
        return 2 * self.n_ef

    @property
    def n_base(self) -> int:
        return 2 * self.n_ef + self.n_z

    @property
    def static_start(self) -> int:
        return self.n_base + self.n_freq + self.n_rate

    @property
    def n_state(self) -> int:
        return self.static_start + self.n_static

    @property
    def n_filtered(self) -> int:
        return self.n_state if self.augmented else self.n_modal

    @classmethod
    def of(cls, config, dynamics) -> StateLayout:
        return cls(n_ef=dynamics.n_ef, n_z=dynamics.n_z, n_freq=config.n_freq,
                   n_rate=config.n_freq if config.sigma_omega_rate > 0 else 0, n_static=config.n_static,
                   augmented=config.method == "augmented")


class TransitionTables:
    """The transitions of one model's whole state (see the module docstring).

    Parameters
    ----------
    config : MembraneConfig
    dynamics : MembraneDynamics
        The model's own discretisation (its exact steps are shared between equal models).
    layout : StateLayout
    """

    #: Entries kept per cache (steps, or steps and fundamentals).
    CACHE_ENTRIES = 256

    def __init__(self, config, dynamics, layout: StateLayout):
        self.config, self.dynamics, self.layout = config, dynamics, layout
        G = dynamics.G_omega[:, layout.n_modal:, layout.n_modal:]
        #: ``d Omega / d omega_i`` of the tracked fundamentals, (n_freq, n_z, n_z).
        self.frequency_generators = np.ascontiguousarray(G[: layout.n_freq])
        self._blocks: dict = {}
        self._last = None           # (dt, reference fundamentals, blocks, dt's key) of the last call
        self._extra: dict = {}      # the frequency and static states' transition per step

    def omegas(self, omega_ref) -> tuple[float, float] | None:
        """The fundamentals of the tables at the reference ``omega_ref``: None where they are the
        config's (exactly), as until tracking or an acquisition moves them."""
        om = (float(omega_ref[0]), float(omega_ref[1]))
        return None if om == self.dynamics.omegas else om

    def blocks(self, dt: float, omega_ref):
        """The transition's blocks in the kernel's layout and ``Q``, for a step ``dt`` at the
        reference fundamentals ``omega_ref`` (cached); :class:`estimator.model.blocks.NotBlockStructured`
        where the transition lacks the block structure. With tracked frequencies, ``C`` and ``D``
        cover ``g = (z, d_omega)`` (the frequency states are random walks; their columns of ``D``
        are left zero here and filled per step by :meth:`fill_frequency_columns`) and ``Q`` adds
        their noise."""
        ref = omega_ref
        last = self._last                               # the per-frame path: mostly the same step again
        # the same step, or one in the same picosecond (the cache's key: t_k+1 - t_k jitters)
        if last is not None and last[1] == (ref[0], ref[1]) and (
                last[0] == dt or (0.0 <= dt < math.inf and round(dt * 1e12) == last[3])):
            return last[2]
        omegas = self.omegas(ref)
        key = (self.dynamics.key(dt), *self.dynamics.omega_key(omegas))
        hit = self._blocks.get(key)
        if hit is None:
            # shared by the estimators of equal models (a fit's evaluations, the held-out folds' repeats)
            exact = None if omegas is None else tuple(float(w) for w in omegas)
            hit = shared_entry(("blocks", *self.dynamics.digest, self._extra_key(), key[0], exact),
                               lambda: self._compute_blocks(dt, key[0], omegas))
            if len(self._blocks) >= self.CACHE_ENTRIES:
                self._blocks.pop(next(iter(self._blocks)))
            self._blocks[key] = hit
        self._last = (dt, (ref[0], ref[1]), hit, key[0])
        return hit

    def _extra_key(self) -> tuple:
        """What the states after the model's add to the transition tables (their dynamics)."""
        c, lay = self.config, self.layout
        return (lay.n_state, lay.n_base, lay.n_filtered, lay.n_freq, lay.n_rate, lay.n_static,
                float(c.sigma_omega), float(c.sigma_omega_rate), float(c.sigma_static))

    def _compute_blocks(self, dt: float, dt_key: int, omegas):
        """:meth:`blocks` computed (the caches missed)."""
        lay = self.layout
        Phi, Q = self.dynamics.discretize(dt, omegas)
        # a closed-form Phi has the blocks by construction (estimator.model.dynamics.ClosedFormTransition)
        Bd, C, D = blocks.kernel_blocks(Phi, lay.n_modal, check=self.dynamics.closed_form is None)
        if lay.n_state > lay.n_base:             # the frequency and static states after the model's
            nb, nz, n0 = lay.n_modal, lay.n_z, lay.n_base
            F_f, Q_f = self._extra_cached(dt_key, dt)
            C2 = np.zeros((nb, C.shape[1] + F_f.shape[0]))
            C2[:, : C.shape[1]] = C
            D2 = np.zeros((nz + F_f.shape[0],) * 2)
            D2[:nz, :nz], D2[nz:, nz:] = D, F_f
            Q2 = np.zeros((lay.n_state, lay.n_state))
            Q2[:n0, :n0], Q2[n0:, n0:] = Q, Q_f
            C, D, Q = C2, D2, Q2
        nf = lay.n_filtered
        return Bd, C, D, np.ascontiguousarray(Q[:nf, :nf])

    def _extra_cached(self, key: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`extra_dynamics` of a step (its cache key ``key``), computed once per step."""
        hit = self._extra.get(key)
        if hit is None:
            if len(self._extra) >= self.CACHE_ENTRIES:
                self._extra.pop(next(iter(self._extra)))
            hit = self._extra[key] = self.extra_dynamics(dt)
        return hit

    def fill_frequency_columns(self, D: np.ndarray, dt: float, x: np.ndarray) -> None:
        """The extended Kalman filter's Jacobian: ``z+ = D(omega) z`` moves with each tracked
        fundamental by ``dt G_i D z`` (``G_i = d Omega / d omega_i``), evaluated at the
        posterior ``x``; written into the frequency columns of ``D`` (in place)."""
        lay = self.layout
        nb, nz = lay.n_modal, lay.n_z
        Dz = D[:nz, :nz] @ x[nb : nb + nz]
        for i in range(lay.n_freq):
            g = self.frequency_generators[i] @ Dz
            D[:nz, nz + i] = dt * g
            if lay.n_rate:                              # the rate's effect within the step
                D[:nz, nz + lay.n_freq + i] = 0.5 * dt * dt * g

    def frequency_prior_std(self, omega_ref) -> np.ndarray:
        """The prior standard deviation of the tracked fundamentals' deviations (and rates) at
        the reference ``omega_ref``, rad/s (and rad/s²)."""
        lay = self.layout
        std = self.config.omega_std * omega_ref[: lay.n_freq]
        if lay.n_rate:                                   # a rate of 2 % of the frequency per second
            std = np.concatenate([std, 0.02 * omega_ref[: lay.n_freq]])
        return std

    def _frequency_dynamics(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Transition and noise of the frequency states: random walks, or with rates
        ``[[1, dt], [0, 1]]`` and the integrated random walk's noise."""
        c, nf = self.config, self.layout.n_freq
        qw = c.sigma_omega**2 * dt
        if not self.layout.n_rate:
            return np.eye(nf), qw * np.eye(nf)
        qa = c.sigma_omega_rate**2
        F = np.block([[np.eye(nf), dt * np.eye(nf)], [np.zeros((nf, nf)), np.eye(nf)]])
        Q = np.block([[(qw + qa * dt**3 / 3) * np.eye(nf), qa * dt**2 / 2 * np.eye(nf)],
                      [qa * dt**2 / 2 * np.eye(nf), qa * dt * np.eye(nf)]])
        return F, Q

    def extra_dynamics(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Transition and noise of the states after the model's: the frequency states, then the
        static states (constants, or random walks of ``sigma_static``)."""
        n_s = self.layout.n_static
        F, Q = self._frequency_dynamics(dt) if self.layout.n_freq else (np.zeros((0, 0)), np.zeros((0, 0)))
        if not n_s:
            return F, Q
        qs = self.config.sigma_static**2 * dt
        k = F.shape[0]
        F2, Q2 = np.eye(k + n_s), np.zeros((k + n_s, k + n_s))
        F2[:k, :k], Q2[:k, :k] = F, Q
        Q2[k:, k:] = qs * np.eye(n_s)
        return F2, Q2

    def dense(self, dt: float, omega_ref, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(Phi, Q)`` of the whole state (the numpy path): the model's at the reference
        ``omega_ref``, extended by the frequency states (their Jacobian columns at ``x``) and the
        static states."""
        lay = self.layout
        Phi, Q = self.dynamics.discretize(dt, self.omegas(omega_ref))
        if lay.n_state == lay.n_base:
            return Phi, Q
        n, nb, nz, n0 = lay.n_state, lay.n_modal, lay.n_z, lay.n_base
        nf = n - n0
        F_f, Q_f = self.extra_dynamics(dt)
        Phi_x = np.zeros((n, n))
        Phi_x[:n0, :n0] = Phi
        Phi_x[n0:, n0:] = F_f
        if lay.n_freq:
            D = np.zeros((nz + nf, nz + nf))
            D[:nz, :nz] = Phi[nb:, nb:]
            self.fill_frequency_columns(D, dt, x)
            Phi_x[nb:n0, n0:] = D[:nz, nz:]
        Q_x = np.zeros((n, n))
        Q_x[:n0, :n0] = Q
        Q_x[n0:, n0:] = Q_f
        return Phi_x, Q_x
