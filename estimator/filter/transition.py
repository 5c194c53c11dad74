"""The transition of the filter's whole state over a step: the membrane model's (Eq. (14),
:class:`estimator.model.dynamics.MembraneDynamics`), extended by the tracked frequencies (the
extended filter's Jacobian columns) and the static states; in the compiled kernel's block
layout (cached per step and reference frequencies) or dense for the numpy path.
:class:`TransitionMixin` is a part of :class:`estimator.MembraneEstimator`."""

from __future__ import annotations

import math

import numpy as np

from estimator.model import blocks
from estimator.model.dynamics import shared_entry


class TransitionMixin:
    """The transitions of :class:`estimator.MembraneEstimator` (see the module docstring)."""

    def _omegas(self, omega_ref=None):
        """The fundamentals of the transition tables (``omega_ref``, default the current
        reference): the config's (exactly) until tracking or an acquisition moves them."""
        ref = self.omega_ref if omega_ref is None else omega_ref
        om = (float(ref[0]), float(ref[1]))
        return None if om == self.dynamics.omegas else om

    def _blocks_for(self, dt: float):
        """The kernel's blocks, or None after switching to the numpy path for good (a transition
        without the block structure: collocation points so ill-placed that the modes couple)."""
        try:
            return self.kernel_blocks(dt)
        except ValueError as e:
            if "block-structured" not in str(e):
                raise
            self.backend = "numpy"
            return None

    def kernel_blocks(self, dt: float, omega_ref=None):
        """The transition's blocks in the kernel's layout and ``Q``, for a step ``dt`` at the
        reference fundamentals ``omega_ref`` (default the current ones; cached); a ValueError
        when the transition lacks the block structure. With tracked frequencies, ``C`` and ``D``
        cover ``g = (z, d_omega)``
        (the frequency states are random walks; their columns of ``D`` are left zero here and
        filled per step by :meth:`fill_frequency_columns`) and ``Q`` adds their noise."""
        ref = self.omega_ref if omega_ref is None else omega_ref
        last = self._last_blocks                        # the per-frame path: mostly the same step again
        # the same step, or one in the same picosecond (the cache's key: t_k+1 - t_k jitters)
        if last is not None and last[1] == (ref[0], ref[1]) and (
                last[0] == dt or (0.0 <= dt < math.inf and round(dt * 1e12) == last[3])):
            return last[2]
        omegas = self._omegas(ref)
        key = (self.dynamics.key(dt), *self.dynamics.omega_key(omegas))
        hit = self._blocks.get(key)
        if hit is None:
            # shared by the estimators of equal models (a fit's evaluations, the held-out folds' repeats)
            exact = None if omegas is None else tuple(float(w) for w in omegas)
            hit = shared_entry(("blocks", *self.dynamics.digest, self._extra_key(), key[0], exact),
                               lambda: self._compute_blocks(dt, key[0], omegas))
            if len(self._blocks) >= 256:
                self._blocks.pop(next(iter(self._blocks)))
            self._blocks[key] = hit
        self._last_blocks = (dt, (ref[0], ref[1]), hit, key[0])
        return hit

    def _extra_key(self) -> tuple:
        """What the states after the model's add to the transition tables (their dynamics)."""
        c = self.config
        return (self.n_state, self.n_base, self._nf, self.n_freq, self.n_rate, self.n_static,
                float(c.sigma_omega), float(c.sigma_omega_rate), float(c.sigma_static))

    def _compute_blocks(self, dt: float, dt_key: int, omegas):
        """:meth:`kernel_blocks` computed (the caches missed)."""
        Phi, Q = self.dynamics.discretize(dt, omegas)
        # a closed-form Phi has the blocks by construction (estimator.model.dynamics.ClosedFormTransition)
        Bd, C, D = blocks.kernel_blocks(Phi, self._nb, check=self.dynamics.closed_form is None)
        if self.n_state > self.n_base:             # the frequency and static states after the model's
            nb, nz, n0 = self._nb, self.n_z, self.n_base
            F_f, Q_f = self._extra_dynamics_cached(dt_key, dt)
            C2 = np.zeros((nb, C.shape[1] + F_f.shape[0]))
            C2[:, : C.shape[1]] = C
            D2 = np.zeros((nz + F_f.shape[0],) * 2)
            D2[:nz, :nz], D2[nz:, nz:] = D, F_f
            Q2 = np.zeros((self.n_state, self.n_state))
            Q2[:n0, :n0], Q2[n0:, n0:] = Q, Q_f
            C, D, Q = C2, D2, Q2
        return Bd, C, D, np.ascontiguousarray(Q[: self._nf, : self._nf])

    def _extra_dynamics_cached(self, key: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_extra_dynamics` of a step (its cache key ``key``), computed once per step."""
        cache = self._extra_cache
        hit = cache.get(key)
        if hit is None:
            if len(cache) >= 256:
                cache.pop(next(iter(cache)))
            hit = cache[key] = self._extra_dynamics(dt)
        return hit

    def fill_frequency_columns(self, D: np.ndarray, dt: float, x: np.ndarray) -> None:
        """The extended Kalman filter's Jacobian: ``z+ = D(omega) z`` moves with each tracked
        fundamental by ``dt G_i D z`` (``G_i = d Omega / d omega_i``), evaluated at the
        posterior ``x``; written into the frequency columns of ``D`` (in place)."""
        nb, nz = self._nb, self.n_z
        Dz = D[:nz, :nz] @ x[nb : nb + nz]
        for i in range(self.n_freq):
            g = self._Gf[i] @ Dz
            D[:nz, nz + i] = dt * g
            if self.n_rate:                              # the rate's effect within the step
                D[:nz, nz + self.n_freq + i] = 0.5 * dt * dt * g

    def _frequency_prior_std(self) -> np.ndarray:
        c = self.config
        std = c.omega_std * self.omega_ref[: self.n_freq]
        if self.n_rate:                                   # a rate of 2 % of the frequency per second
            std = np.concatenate([std, 0.02 * self.omega_ref[: self.n_freq]])
        return std

    def _frequency_dynamics(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Transition and noise of the frequency states: random walks, or with rates
        ``[[1, dt], [0, 1]]`` and the integrated random walk's noise."""
        c, nf = self.config, self.n_freq
        qw = c.sigma_omega**2 * dt
        if not self.n_rate:
            return np.eye(nf), qw * np.eye(nf)
        qa = c.sigma_omega_rate**2
        F = np.block([[np.eye(nf), dt * np.eye(nf)], [np.zeros((nf, nf)), np.eye(nf)]])
        Q = np.block([[(qw + qa * dt**3 / 3) * np.eye(nf), qa * dt**2 / 2 * np.eye(nf)],
                      [qa * dt**2 / 2 * np.eye(nf), qa * dt * np.eye(nf)]])
        return F, Q

    def _extra_dynamics(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Transition and noise of the states after the model's: the frequency states, then the
        static states (constants, or random walks of ``sigma_static``)."""
        n_s = self.n_static
        F, Q = self._frequency_dynamics(dt) if self.n_freq else (np.zeros((0, 0)), np.zeros((0, 0)))
        if not n_s:
            return F, Q
        qs = self.config.sigma_static**2 * dt
        k = F.shape[0]
        F2, Q2 = np.eye(k + n_s), np.zeros((k + n_s, k + n_s))
        F2[:k, :k], Q2[:k, :k] = F, Q
        Q2[k:, k:] = qs * np.eye(n_s)
        return F2, Q2

    def _dense_transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``(Phi, Q)`` of the whole state (the numpy path): the model's, extended by the
        frequency states (and their Jacobian columns) and the static states."""
        Phi, Q = self.dynamics.discretize(dt, self._omegas())
        if self.n_state == self.n_base:
            return Phi, Q
        n, nb, nz = self.n_state, self._nb, self.n_z
        nf = n - self.n_base
        F_f, Q_f = self._extra_dynamics(dt)
        Phi_x = np.zeros((n, n))
        Phi_x[: self.n_base, : self.n_base] = Phi
        Phi_x[self.n_base :, self.n_base :] = F_f
        if self.n_freq:
            D = np.zeros((nz + nf, nz + nf))
            D[:nz, :nz] = Phi[nb:, nb:]
            self.fill_frequency_columns(D, dt, self.x)
            Phi_x[nb : self.n_base, self.n_base :] = D[:nz, nz:]
        Q_x = np.zeros((n, n))
        Q_x[: self.n_base, : self.n_base] = Q
        Q_x[self.n_base :, self.n_base :] = Q_f
        return Phi_x, Q_x

    def transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``(Phi, Q)`` of the whole state over a step ``dt`` from the current posterior: the
        transition the next prediction uses (with tracked frequencies, the extended filter's
        Jacobian at the current deviations). The ``augmented`` method only."""
        if self.config.method != "augmented":
            raise ValueError("the transition of the whole state exists for the augmented method only")
        return self._dense_transition(float(dt))
