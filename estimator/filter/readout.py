"""Read-out of the filter's state: the deflection at markers, at any point ``(r, phi)`` and on a
mesh of the disk (Eq. (7)), with its standard deviation, and the reconstructed excitation
(Eq. (10)). :class:`ReadoutMixin` is a part of :class:`estimator.MembraneEstimator`."""

from __future__ import annotations

import numpy as np

from estimator.filter import kernel
from estimator.model.excitation import state_to_coefficients
from estimator.model.modes import disk_mesh


def readout_index(config, n_state: int) -> np.ndarray:
    """The state indices that :func:`estimator.run.filter_run.point_rows` reads: the modal amplitudes, then the frame
    states (the last three of the state, :meth:`MembraneEstimator._static_rows`) when the
    model has them."""
    n_ef = config.n_ef
    if not config.frame_states:
        return np.arange(n_ef)
    return np.concatenate([np.arange(n_ef), np.arange(n_state - 3, n_state)])


def modal_std(psi: np.ndarray, P_alpha: np.ndarray) -> np.ndarray:
    """Standard deviation of the deflection ``psi^T alpha`` (Eq. (7)) under ``cov(alpha) = P_alpha``.

    Parameters
    ----------
    psi : ndarray of shape (P, N_EF) or (N_EF,)
        Eigenfunction rows of the points (``basis.values``).
    P_alpha : ndarray of shape (N_EF, N_EF), or (F, N_EF, N_EF) for a series of frames

    Returns
    -------
    ndarray of shape (P,), (F, P), (F,) or ()
    """
    psi = np.asarray(psi, dtype=np.float64)
    if P_alpha.ndim == 2:
        var = ((psi @ P_alpha) * psi).sum(axis=-1)   # a BLAS product: several times faster than einsum here
    else:
        var = np.einsum("...i,kij,...j->k...", psi, P_alpha, psi)
    return np.sqrt(np.maximum(var, 0.0))


class ReadoutMixin:
    """The read-out of :class:`estimator.MembraneEstimator` (see the module docstring)."""

    def estimate(self, t: float, *, return_std: bool = False):
        """Prediction step: deflections at all markers at time ``t`` >= the last update.

        Returns
        -------
        mean : ndarray of shape (n_markers,)
            mm; with ``return_std``, also the standard deviation of the same shape.
        """
        if self.backend == "numba":
            x, P = self._prior(self._check_time(t))
            if self.backend == "numba":                # (a prior without the block structure switches for good)
                if not return_std:
                    mean = np.empty(self._Hm.shape[0])
                    kernel.readout_mean(x, self._Hm, self._cols, mean)
                    return mean
                mean, std, G = self._read
                ws = self._ws
                kernel.readout(x, P, self._Hm, self._cols, mean, std, G, ws.Pcc, ws.iw, ws.dw, ws.ch)
                return mean.copy(), std.copy()
        return self.deflection_at(self.H_markers, t, return_std=return_std)

    def _H_numpy(self) -> np.ndarray:
        """H for the numpy path's update (which acts on the leading states): on ``alpha`` alone,
        or dense over the filter's states when there are static states."""
        if not self.n_static:
            return self.H
        Hd = np.zeros((self.H.shape[0], self._nf))
        Hd[:, self.measurement_columns] = self.H
        return Hd

    def deflection_at(self, rows: np.ndarray, t: float | None = None, *, return_std: bool = True):
        """Deflection for precomputed read-out rows: eigenfunction values ``psi`` (P, N_EF) (see
        ``basis.values``: the membrane's deflection, Eq. (7)), or rows of :attr:`H_markers`
        (P, N_EF + n_static: the deflection a marker's measurement would show)."""
        if t is None:
            x, P = self.x, self.P
        else:
            x, P = self._prior(self._check_time(t))
        rows = np.asarray(rows)
        cols = self.measurement_columns if rows.shape[-1] == self.measurement_columns.size else np.arange(self.n_ef)
        mean = rows @ x[cols]
        if not return_std:
            return mean
        return mean, modal_std(rows, P[np.ix_(cols, cols)])

    def deflection(self, r, phi, t: float | None = None):
        """Deflection mean and standard deviation at points ``(r, phi)``, Eq. (7).

        Parameters
        ----------
        r, phi : array_like of shape (P,)
            Polar membrane coordinates, mm and rad (``r <= radius_mm``).
        t : float, optional
            Time (>= the last update); default the time of the last update (posterior).

        Returns
        -------
        mean, std : ndarray of shape (P,), mm
        """
        r = np.atleast_1d(np.asarray(r, dtype=np.float64))
        if np.any(~np.isfinite(r) | (r < 0) | (r > self.config.radius_mm)):
            raise ValueError(f"r must lie in [0, radius_mm={self.config.radius_mm}]")
        return self.deflection_at(self.basis.values(r, phi), t)

    def mesh(self, n_rings: int = 12, n_sectors: int = 48, t: float | None = None):
        """Deflection on a triangulated disk (see :func:`estimator.model.modes.disk_mesh`).

        Returns
        -------
        xy : ndarray of shape (V, 2)
        faces : ndarray of int, shape (T, 3)
        mean, std : ndarray of shape (V,), mm
        """
        xy, faces = disk_mesh(self.config.radius_mm, n_rings, n_sectors)
        r, phi = np.hypot(xy[:, 0], xy[:, 1]), np.arctan2(xy[:, 1], xy[:, 0])
        mean, std = self.deflection_at(self.basis.values(r, phi), t)
        return xy, faces, mean, std

    def excitation(self, t: float | None = None) -> np.ndarray:
        """Reconstructed time parts ``p_i(t)`` of shape (N_TE,), Eq. (10)."""
        x = self.x if t is None else self._prior(self._check_time(t))[0]
        return self.dynamics.readout @ x[self._nb : self.n_base]

    def fourier_coefficients(self) -> np.ndarray:
        """Current ``theta`` of shape (N_TE, 2 N_TP + 1), ``(c, a_1, b_1, ...)`` of Eq. (10)."""
        t = 0.0 if self.t is None else self.t
        if self.config.respiratory or self.n_freq or self.config.acquire_s is not None:
            raise ValueError("Fourier coefficients in the paper's form exist for one series at its fixed, given "
                             "frequency only")
        return state_to_coefficients(self.x[self._nb : self.n_base], t, self.config.omega, self.config.n_te)
