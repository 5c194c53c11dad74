"""The block structure of the membrane's transition that the compiled kernel exploits
(:mod:`estimator.filter.kernel`): one 2 x 2 block per mode on ``(alpha_i, alpha'_i)``, the modes driven
by the oscillators, the oscillators' own block."""

from __future__ import annotations

import numpy as np

__all__ = ["NotBlockStructured", "structure", "kernel_blocks"]


class NotBlockStructured(ValueError):
    """A transition without the kernel's block structure (collocation points so ill-placed that
    the modes couple): the compiled kernel cannot take it, the numpy path can. The frame loops
    and the step object fall back on this type, never on a message's text."""


def structure(Phi: np.ndarray, nb: int, *, tol: float = 1e-12):
    """The blocks ``(B2, C, D)`` of a transition ``Phi`` of the form above.

    ``B2`` is of shape (nb // 2, 2, 2), ``B2[i] = Phi[[i, i + ne]][:, [i, i + ne]]``.
    Raises :class:`NotBlockStructured` when ``Phi`` does not have that form (entries outside the blocks
    larger than ``tol`` times its largest entry).
    """
    ne = nb // 2
    n = Phi.shape[0]
    idx = np.arange(ne)
    B2 = np.empty((ne, 2, 2))
    B2[:, 0, 0] = Phi[idx, idx]
    B2[:, 0, 1] = Phi[idx, idx + ne]
    B2[:, 1, 0] = Phi[idx + ne, idx]
    B2[:, 1, 1] = Phi[idx + ne, idx + ne]
    rest = Phi[:nb, :nb].copy()
    rest[idx, idx] = rest[idx, idx + ne] = rest[idx + ne, idx] = rest[idx + ne, idx + ne] = 0.0
    scale = max(float(np.abs(Phi).max()), 1e-300)
    off = max(float(np.abs(rest).max()), float(np.abs(Phi[nb:, :nb]).max()) if n > nb else 0.0)
    if off > tol * scale:
        raise NotBlockStructured(f"the transition is not block-structured (largest entry outside the blocks "
                         f"{off:.3g}, relative {off / scale:.3g})")
    return B2, np.ascontiguousarray(Phi[:nb, nb:]), np.ascontiguousarray(Phi[nb:, nb:])


def kernel_blocks(Phi: np.ndarray, nb: int, *, check: bool = True):
    """``(Bd, C, D)`` in the kernel's layout: the mode blocks as four rows ``b00, b01, b10, b11``
    of shape (4, nb // 2), then ``C`` (nb, ng) and ``D`` (ng, ng), C-contiguous. ``check=False``
    for a ``Phi`` block-structured by construction (the entries outside the blocks are not looked at)."""
    if check:
        structure(Phi, nb)
    ne = nb // 2
    idx = np.arange(ne)
    Bd = np.empty((4, ne))
    Bd[0], Bd[1], Bd[2], Bd[3] = Phi[idx, idx], Phi[idx, idx + ne], Phi[idx + ne, idx], Phi[idx + ne, idx + ne]
    return Bd, np.ascontiguousarray(Phi[:nb, nb:]), np.ascontiguousarray(Phi[nb:, nb:])
