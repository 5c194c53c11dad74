"""A finite-element solver of the damped membrane equation, independent of the estimator.

Solves the paper's Eq. (5) (polar Laplacian written correctly) on the disk ``r < a``::

    rho u_tt + d u_t - mu laplacian(u) = f(x, y, t) = X(x, y) p(t),    u = 0 on r = a,

with linear (P1) triangles on a ring mesh of the disk (:func:`disk_fem_mesh`), a
consistent mass matrix, and Newmark's average-acceleration scheme in time
(unconditionally stable, second order). The state can be started on the periodic steady
state of a Fourier-series load (harmonic balance), so a short spin-up suffices.

It shares no code with ``estimator/``: the tests compare it with the closed-form Bessel
series of a uniformly loaded membrane and with grid refinement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu
from scipy.spatial import Delaunay

__all__ = ["FemMesh", "disk_fem_mesh", "MembraneFem"]


@dataclass(frozen=True, eq=False)
class FemMesh:
    """A triangulated disk.

    Attributes
    ----------
    nodes : ndarray of shape (V, 2)
        Node coordinates (x, y), mm.
    triangles : ndarray of int, shape (T, 3)
    boundary : ndarray of bool, shape (V,)
        Nodes on the rim (Dirichlet).
    radius_mm : float
    """

    nodes: np.ndarray
    triangles: np.ndarray
    boundary: np.ndarray
    radius_mm: float

    def interpolation(self, xy) -> sparse.csr_matrix:
        """Sparse matrix (P, V) evaluating the P1 field at points ``xy`` (P, 2); zero outside."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        tri = self._delaunay()
        simplex = tri.find_simplex(xy)
        inside = simplex >= 0
        T = tri.transform[simplex[inside]]
        b = np.einsum("ijk,ik->ij", T[:, :2], xy[inside] - T[:, 2])
        bary = np.column_stack([b, 1 - b.sum(axis=1)])
        rows = np.repeat(np.flatnonzero(inside), 3)
        cols = tri.simplices[simplex[inside]].ravel()
        return sparse.csr_matrix((bary.ravel(), (rows, cols)), shape=(xy.shape[0], self.nodes.shape[0]))

    def _delaunay(self) -> Delaunay:
        cached = self.__dict__.get("_tri")
        if cached is None:
            cached = Delaunay(self.nodes)
            object.__setattr__(self, "_tri", cached)
        return cached


def disk_fem_mesh(radius_mm: float, h_mm: float) -> FemMesh:
    """Rings of nodes ``i h`` apart with ``~2 pi i`` nodes each, Delaunay-triangulated.

    Triangles are close to equilateral with edges of about ``h_mm``; the rim ring lies
    exactly on ``r = radius_mm``.
    """
    n_rings = max(2, int(np.ceil(radius_mm / h_mm)))
    pts = [np.zeros((1, 2))]
    for i in range(1, n_rings + 1):
        r = radius_mm * i / n_rings
        n = max(6, int(round(2 * np.pi * i)))
        ang = 2 * np.pi * (np.arange(n) + 0.5 * (i % 2)) / n
        pts.append(np.column_stack([r * np.cos(ang), r * np.sin(ang)]))
    nodes = np.vstack(pts)
    tri = Delaunay(nodes)
    boundary = np.zeros(nodes.shape[0], bool)
    boundary[-len(pts[-1]) :] = True
    mesh = FemMesh(nodes, tri.simplices.astype(np.int64), boundary, float(radius_mm))
    object.__setattr__(mesh, "_tri", tri)
    return mesh


def _assemble(mesh: FemMesh) -> tuple[sparse.csr_matrix, sparse.csr_matrix]:
    """P1 stiffness (of -laplacian) and consistent mass matrices."""
    p = mesh.nodes[mesh.triangles]                      # (T, 3, 2)
    x, y = p[..., 0], p[..., 1]
    b = np.stack([y[:, 1] - y[:, 2], y[:, 2] - y[:, 0], y[:, 0] - y[:, 1]], axis=1)
    c = np.stack([x[:, 2] - x[:, 1], x[:, 0] - x[:, 2], x[:, 1] - x[:, 0]], axis=1)
    area2 = x[:, 0] * b[:, 0] + x[:, 1] * b[:, 1] + x[:, 2] * b[:, 2]
    area = 0.5 * np.abs(area2)
    Ke = (b[:, :, None] * b[:, None, :] + c[:, :, None] * c[:, None, :]) / (4 * area)[:, None, None]
    Me = (np.ones((3, 3)) + np.eye(3))[None] * (area / 12)[:, None, None]
    rows = np.repeat(mesh.triangles, 3, axis=1).ravel()
    cols = np.tile(mesh.triangles, (1, 3)).ravel()
    n = mesh.nodes.shape[0]
    K = sparse.csr_matrix((Ke.ravel(), (rows, cols)), shape=(n, n))
    M = sparse.csr_matrix((Me.ravel(), (rows, cols)), shape=(n, n))
    return K, M


class MembraneFem:
    """Newmark time stepping of ``rho M u'' + d M u' + mu K u = M X p(t)`` on the free nodes.

    Parameters
    ----------
    mesh : FemMesh
    mu, d, rho : float
        Material constants (mm, s units as in the estimator).
    shape : ndarray of shape (V,)
        The spatial load ``X`` at the nodes.
    dt : float
        Time step, s.
    """

    def __init__(self, mesh: FemMesh, *, mu: float, d: float, rho: float, shape: np.ndarray, dt: float):
        if min(mu, rho) <= 0 or d < 0 or dt <= 0:
            raise ValueError(f"need mu > 0, rho > 0, d >= 0, dt > 0; got mu={mu}, rho={rho}, d={d}, dt={dt}")
        self.mesh, self.mu, self.d, self.rho, self.dt = mesh, mu, d, rho, dt
        K, M = _assemble(mesh)
        free = np.flatnonzero(~mesh.boundary)
        self.free = free
        self.K = (mu * K)[free][:, free].tocsc()
        self.M = (rho * M)[free][:, free].tocsc()
        self.C = (d * M)[free][:, free].tocsc()
        self.load = (M @ np.asarray(shape, dtype=np.float64))[free]
        # Newmark, beta = 1/4, gamma = 1/2: (M + dt/2 C + dt^2/4 K) a+ = f+ - C v* - K u*
        self._lu = splu((self.M + 0.5 * dt * self.C + 0.25 * dt**2 * self.K).tocsc())
        n = free.size
        self.u, self.v, self.a = np.zeros(n), np.zeros(n), np.zeros(n)
        self.t = 0.0

    def field(self, u_free: np.ndarray | None = None) -> np.ndarray:
        """Nodal deflection of shape (V,) (zero on the rim)."""
        out = np.zeros(self.mesh.nodes.shape[0])
        out[self.free] = self.u if u_free is None else u_free
        return out

    def start_periodic(self, t0: float, omega: float, coeffs: np.ndarray) -> None:
        """Start at ``t0`` on the steady state of ``p(t) = Re sum_j P_j exp(i j omega t)``.

        ``coeffs[j]`` is the complex amplitude ``P_j`` of harmonic j (``coeffs[0]`` real).
        """
        u = np.zeros(self.free.size, complex)
        v = np.zeros_like(u)
        a = np.zeros_like(u)
        for j, P in enumerate(coeffs):
            w = j * omega
            A = (self.K - w**2 * self.M + 1j * w * self.C).tocsc()
            uj = splu(A).solve(self.load.astype(complex)) * P * np.exp(1j * w * t0)
            u += uj
            v += 1j * w * uj
            a += -(w**2) * uj
        self.u, self.v, self.a, self.t = u.real.copy(), v.real.copy(), a.real.copy(), t0
        # make the acceleration consistent with the discrete equation at t0
        p0 = float(np.real(np.sum(np.asarray(coeffs) * np.exp(1j * omega * np.arange(len(coeffs)) * t0))))
        self.a = self._solve_mass(self.load * p0 - self.C @ self.v - self.K @ self.u)

    def _solve_mass(self, rhs: np.ndarray) -> np.ndarray:
        cached = self.__dict__.get("_mass_lu")
        if cached is None:
            cached = self._mass_lu = splu(self.M)
        return cached.solve(rhs)

    def step(self, p_next: float) -> None:
        """Advance one step to ``t + dt`` with the load amplitude ``p(t + dt)``."""
        dt = self.dt
        u_star = self.u + dt * self.v + 0.25 * dt**2 * self.a
        v_star = self.v + 0.5 * dt * self.a
        a_new = self._lu.solve(self.load * p_next - self.C @ v_star - self.K @ u_star)
        self.u = u_star + 0.25 * dt**2 * a_new
        self.v = v_star + 0.5 * dt * a_new
        self.a = a_new
        self.t += dt
