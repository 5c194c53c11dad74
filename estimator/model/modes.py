"""The membrane model of Section III-A: Bessel eigenmodes, excitation shapes, collocation.

A circular membrane of radius ``a`` with fixed rim obeys the damped wave equation
(the paper's Eq. (5) with the polar Laplacian written correctly)::

    mu (u_rr + u_r / r + u_phiphi / r**2) - rho u_tt - d u_t = -f,   u(a, phi, t) = 0.

Its eigenfunctions (Eq. (8)) are ``U_mn1 = cos(n phi) J_n(k_mn r)`` and
``U_mn2 = sin(n phi) J_n(k_mn r)`` with ``k_mn = c_mn / a`` and ``c_mn`` the m-th
positive zero of ``J_n``; each satisfies ``laplacian(U) = -k_mn**2 U``. The paper counts
``N_EF = 2 M (N + 1)`` functions, which includes the identically zero ``sin(0 phi)``
ones; they are dropped here, so ``N_EF = M (2 N + 1)`` (21 for M = N = 3).

Modes are ordered by wave number ``k`` (lowest first), ties by ``n`` then cos before
sin, so "the first N_TE eigenfunctions" are the slowest ones.

Collocation (Eqs. (11)-(12)): evaluating the expansion at ``N_CP`` points gives::

    mu Psi_mu alpha - d Psi_d alpha' - rho Psi_rho alpha'' = -X p,

with ``Psi_d = Psi_rho = Psi`` (eigenfunction values), ``Psi_mu`` the Laplacian of the
eigenfunctions at the points, and ``X`` the excitation shapes there. With the state
``beta = (alpha, alpha')`` this is Eq. (14), ``E beta' = A beta + B (u + w)``, where
``u = X p`` is the force at the collocation points and ``w`` force noise there.
For ``N_CP >= N_EF`` and ``rank(Psi) = N_EF`` the least-squares pseudo-inverse of ``E``
gives ``beta' = A_r beta + B_r (u + w)``, which is exactly the decoupled modal system
``rho alpha'' + d alpha' + mu k**2 alpha = Psi^+ (X p + w)``.

References
----------
T. Bader, A. Wiedemann, K. Roberts, U. D. Hanebeck, "Model-based Motion Estimation of
Elastic Surfaces for Minimally Invasive Cardiac Surgery", Sections III-A and III-B.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from scipy import special

__all__ = [
    "ModalBasis",
    "CollocationSystem",
    "bessel_zeros",
    "excitation_shapes",
    "collocation_system",
    "disk_mesh",
    "eigenfunctions_at",
    "EXCITATION_SHAPES",
]

from estimator.model.config import EXCITATION_SHAPES  # noqa: E402 (the one definition; config needs no scipy)


def bessel_zeros(N: int, M: int) -> np.ndarray:
    """Positive zeros of the Bessel functions ``J_0 .. J_N``.

    Returns
    -------
    ndarray of shape (N + 1, M)
        ``c[n, m - 1]`` is the m-th positive zero of ``J_n``.
    """
    return np.array([special.jn_zeros(n, M) for n in range(N + 1)], dtype=np.float64)


class ModalBasis:
    """The ``N_EF = M (2N + 1)`` eigenfunctions of a fixed-rim circular membrane.

    Parameters
    ----------
    M : int
        Radial mode count (m = 1..M), at least 1.
    N : int
        Highest angular order (n = 0..N), at least 0.
    radius_mm : float
        Membrane radius ``a``.

    Attributes
    ----------
    m, n : ndarray of int, shape (N_EF,)
        Radial index (1-based) and angular order of each mode.
    is_sin : ndarray of bool, shape (N_EF,)
        True for ``sin(n phi)`` modes, False for ``cos(n phi)``.
    k : ndarray of shape (N_EF,)
        Wave numbers ``c_mn / a`` in 1/mm.
    """

    def __init__(self, M: int, N: int, radius_mm: float):
        if int(M) != M or M < 1:
            raise ValueError(f"M must be an integer >= 1, got {M!r}")
        if int(N) != N or N < 0:
            raise ValueError(f"N must be an integer >= 0, got {N!r}")
        if not np.isfinite(radius_mm) or radius_mm <= 0:
            raise ValueError(f"radius_mm must be > 0, got {radius_mm!r}")
        self.M, self.N, self.radius_mm = int(M), int(N), float(radius_mm)
        zeros = bessel_zeros(self.N, self.M)
        rows = []
        for n in range(self.N + 1):
            for m in range(1, self.M + 1):
                rows.append((zeros[n, m - 1], n, 0, m))
                if n > 0:
                    rows.append((zeros[n, m - 1], n, 1, m))
        rows.sort()
        c = np.array([r[0] for r in rows])
        self.n = np.array([r[1] for r in rows], dtype=int)
        self.is_sin = np.array([r[2] for r in rows], dtype=bool)
        self.m = np.array([r[3] for r in rows], dtype=int)
        self.k = c / self.radius_mm

    @property
    def size(self) -> int:
        """``N_EF``, the number of eigenfunctions."""
        return self.k.size

    def _angular(self, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(Theta, Theta_phiphi)`` of shape (P, N_EF): cos/sin(n phi) and its 2nd derivative."""
        nphi = phi[:, None] * self.n[None, :]
        theta = np.where(self.is_sin, np.sin(nphi), np.cos(nphi))
        return theta, -(self.n**2)[None, :] * theta

    def values(self, r, phi) -> np.ndarray:
        """Eigenfunction values ``psi_i(r, phi)``.

        Parameters
        ----------
        r, phi : array_like of shape (P,)
            Polar membrane coordinates, mm and rad.

        Returns
        -------
        ndarray of shape (P, N_EF)
        """
        r, phi = _polar(r, phi)
        theta, _ = self._angular(phi)
        return theta * special.jv(self.n[None, :], self.k[None, :] * r[:, None])

    def laplacian(self, r, phi) -> np.ndarray:
        """Polar Laplacian ``psi_rr + psi_r / r + psi_phiphi / r**2`` of each eigenfunction.

        Computed from ``J_n'`` and ``J_n''`` (the correct form of the operator that the
        paper's Eq. (5) prints with ``1/r`` and ``1/r**2`` swapped). At ``r = 0``, where the
        two singular terms cancel, the analytic limit ``-k**2 psi`` is used.

        Returns
        -------
        ndarray of shape (P, N_EF)
        """
        r, phi = _polar(r, phi)
        theta, theta_pp = self._angular(phi)
        kr = self.k[None, :] * r[:, None]
        n = self.n[None, :]
        radial = special.jv(n, kr)
        d1 = self.k[None, :] * special.jvp(n, kr, 1)
        d2 = self.k[None, :] ** 2 * special.jvp(n, kr, 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            lap = theta * (d2 + d1 / r[:, None]) + theta_pp * radial / r[:, None] ** 2
        at_centre = r < 1e-9 * self.radius_mm
        if at_centre.any():
            lap[at_centre] = -(self.k**2)[None, :] * (theta * radial)[at_centre]
        return lap

    def describe(self) -> list[str]:
        """Human-readable labels, e.g. ``'m=1 n=2 sin'``."""
        return [
            f"m={m} n={n} {'sin' if s else 'cos'}" for m, n, s in zip(self.m, self.n, self.is_sin)
        ]


def _polar(r, phi) -> tuple[np.ndarray, np.ndarray]:
    r = np.atleast_1d(np.asarray(r, dtype=np.float64))
    phi = np.atleast_1d(np.asarray(phi, dtype=np.float64))
    if r.ndim != 1 or r.shape != phi.shape:
        raise ValueError(f"r and phi must be 1-D arrays of one length, got {r.shape} and {phi.shape}")
    return r, phi


def excitation_shapes(kind: str, n_te: int, basis: ModalBasis, r, phi) -> np.ndarray:
    """The known spatial excitation functions ``X_i`` of Eq. (9), evaluated at points.

    ``kind='uniform'``: ``X_1 = 1`` (uniform pressure), and for ``N_TE > 1`` the further
    ``X_2 .. X_N_TE`` are the first ``N_TE - 1`` eigenfunctions.
    ``kind='modes'``: ``X_i`` is the i-th eigenfunction (``N_TE <= N_EF``).

    Returns
    -------
    ndarray of shape (P, N_TE)
    """
    if kind not in EXCITATION_SHAPES:
        raise ValueError(f"excitation must be one of {EXCITATION_SHAPES}, got {kind!r}")
    n_modes = n_te - 1 if kind == "uniform" else n_te
    if n_modes > basis.size:
        raise ValueError(
            f"n_te={n_te} with excitation={kind!r} needs {n_modes} eigenfunctions, "
            f"but M={basis.M}, N={basis.N} give only N_EF={basis.size}"
        )
    psi = basis.values(r, phi)[:, :n_modes]
    if kind == "uniform":
        return np.hstack([np.ones((psi.shape[0], 1)), psi])
    return psi


@dataclass(frozen=True, eq=False)
class CollocationSystem:
    """Eqs. (12) and (14) at the collocation points, and the reduced first-order system.

    Attributes
    ----------
    Psi : ndarray of shape (N_CP, N_EF)
        Eigenfunction values (``Psi_d = Psi_rho`` of Eq. (12)).
    Psi_mu : ndarray of shape (N_CP, N_EF)
        Laplacian of the eigenfunctions (``Psi_mu`` of Eq. (12)).
    X : ndarray of shape (N_CP, N_TE)
        Excitation shapes at the collocation points.
    E, A : ndarray of shape (N_EF + N_CP, 2 N_EF)
    B : ndarray of shape (N_EF + N_CP, N_CP)
        Eq. (14), ``E beta' = A beta + B (u + w)``, ``beta = (alpha, alpha')``.
    A_r : ndarray of shape (2 N_EF, 2 N_EF)
    B_r : ndarray of shape (2 N_EF, N_CP)
        The reduced system ``A_r = E^+ A``, ``B_r = E^+ B``: ``beta' = A_r beta + B_r (u + w)``.
    """

    Psi: np.ndarray
    Psi_mu: np.ndarray
    X: np.ndarray
    E: np.ndarray
    A: np.ndarray
    B: np.ndarray
    A_r: np.ndarray
    B_r: np.ndarray


_EVALUATED: OrderedDict = OrderedDict()


def eigenfunctions_at(basis: ModalBasis, r, phi) -> tuple[np.ndarray, np.ndarray]:
    """``(values, laplacian)`` of the eigenfunctions at points, each (P, N_EF), remembered for the
    last 64 point sets (a fit rebuilds the model for new material constants at the same points).
    The arrays returned are read-only."""
    r, phi = _polar(r, phi)
    key = (basis.M, basis.N, basis.radius_mm, r.tobytes(), phi.tobytes())
    hit = _EVALUATED.get(key)
    if hit is None:
        hit = (basis.values(r, phi), basis.laplacian(r, phi))
        for a in hit:
            a.flags.writeable = False
        _EVALUATED[key] = hit
        if len(_EVALUATED) > 64:
            _EVALUATED.popitem(last=False)
    else:
        _EVALUATED.move_to_end(key)
    return hit


def collocation_system(
    basis: ModalBasis, r, phi, *, mu: float, d: float, rho: float, excitation: str = "uniform", n_te: int = 1
) -> CollocationSystem:
    """Build Eq. (12) at collocation points ``(r, phi)`` and reduce it to Eq. (14).

    Raises
    ------
    ValueError
        When ``rank(E) < 2 N_EF``: too few collocation points (or points in a degenerate
        arrangement) for the modes asked for. The message says how many are needed.
    """
    Psi, Psi_mu = eigenfunctions_at(basis, r, phi)
    X = excitation_shapes(excitation, n_te, basis, r, phi)
    n_cp, n_ef = Psi.shape
    rank = np.linalg.matrix_rank(Psi)
    if rank < n_ef:
        raise ValueError(
            f"collocation points: {n_cp} points give rank(E) = {n_ef + rank} < 2 N_EF = {2 * n_ef}; "
            f"M={basis.M}, N={basis.N} has N_EF = {n_ef} eigenfunctions and needs at least {n_ef} "
            f"collocation points in general position (spread over radius and angle): "
            f"add points or lower M or N"
        )
    if np.linalg.matrix_rank(X) < X.shape[1]:
        raise ValueError(
            f"collocation points: the {X.shape[1]} excitation shapes are linearly dependent at the "
            f"{n_cp} collocation points, so the setpoints of Eq. (12) cannot be solved for"
        )
    I, Z = np.eye(n_ef), np.zeros((n_ef, n_ef))
    # Eq. (14): the first block row is alpha' = alpha', the second is Eq. (12) at the points.
    E = np.block([[I, Z], [np.zeros((n_cp, n_ef)), rho * Psi]])
    A = np.block([[Z, I], [mu * Psi_mu, -d * Psi]])
    B = np.vstack([np.zeros((n_ef, n_cp)), np.eye(n_cp)])
    E_pinv = np.linalg.pinv(E)
    return CollocationSystem(Psi=Psi, Psi_mu=Psi_mu, X=X, E=E, A=A, B=B, A_r=E_pinv @ A, B_r=E_pinv @ B)


def disk_mesh(radius_mm: float, n_rings: int = 12, n_sectors: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """A triangulated disk: a centre vertex and ``n_rings`` rings of ``n_sectors`` vertices.

    Returns
    -------
    xy : ndarray of shape (1 + n_rings * n_sectors, 2)
        Vertex membrane coordinates, mm; the last ring lies on the rim.
    faces : ndarray of int, shape (n_sectors * (2 n_rings - 1), 3)
        Counter-clockwise triangles seen from +z.
    """
    if n_rings < 1 or n_sectors < 3:
        raise ValueError(f"disk_mesh needs n_rings >= 1 and n_sectors >= 3, got {n_rings}, {n_sectors}")
    rr = radius_mm * np.arange(1, n_rings + 1) / n_rings
    ang = 2 * np.pi * np.arange(n_sectors) / n_sectors
    ring_xy = np.stack([np.outer(rr, np.cos(ang)), np.outer(rr, np.sin(ang))], axis=-1).reshape(-1, 2)
    xy = np.vstack([[0.0, 0.0], ring_xy])
    s = np.arange(n_sectors)
    s1 = (s + 1) % n_sectors
    faces = [np.stack([np.zeros(n_sectors, int), 1 + s, 1 + s1], axis=1)]
    for i in range(n_rings - 1):
        a0, b0 = 1 + i * n_sectors, 1 + (i + 1) * n_sectors
        faces.append(np.stack([a0 + s, b0 + s, b0 + s1], axis=1))
        faces.append(np.stack([a0 + s, b0 + s1, a0 + s1], axis=1))
    return xy, np.vstack(faces)
